"""polab's environments as Gymnasium environments.

Importing the package registers every native id of polab's registry as ``polab/<ID>``::

    import gymnasium
    import polab_envs

    env = gymnasium.make("polab/POCanon16-v0", window="seq_length")
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(env.unwrapped.heuristic_action())
    info["cost"]

``gymnasium.make("polab_envs:polab/POCanon16-v0")`` imports the package itself. The ids that
polab runs through its Gymnasium bridge (``HalfCheetahCost-v0``, ``POHalfCheetah-v0``) are
Gymnasium's MuJoCo environments with a wrapper and are not registered here.
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple, TypedDict

import gymnasium

from polab_envs import _native
from polab_envs._env import PolabEnv, params_json

__all__ = [
    "NAMESPACE",
    "EnvSpec",
    "Episode",
    "PolabEnv",
    "heuristic_episodes",
    "ids",
    "register",
    "spec",
]

NAMESPACE = "polab"
"""The Gymnasium namespace of polab's ids: ``polab/<ID>``."""


class EnvSpec(TypedDict):
    """A polab id as its registry holds it."""

    id: str
    kind: str
    seq_length: int
    max_episode_steps: int | None
    params: dict[str, Any]


def ids() -> list[str]:
    """Every native polab id (without the namespace), in registration order."""
    return _native.ids()


def spec(env_id: str) -> EnvSpec:
    """The spec of ``env_id``: its kind, L, polab's time limit and every parameter's value.

    Raises KeyError for an unknown id, with polab's suggestions.
    """
    parsed: EnvSpec = json.loads(_native.spec_json(env_id))
    return parsed


class Episode(NamedTuple):
    """The totals of one episode."""

    ret: float
    cost: float
    length: int


def heuristic_episodes(
    env_id: str,
    episodes: int = 1,
    seed: int = 0,
    **params: Any,  # noqa: ANN401 (a parameter is any JSON value)
) -> list[Episode]:
    """Runs the heuristic controller of ``env_id`` in Rust, as ``polab envs rollout`` does.

    The first episode is reset with ``seed``, the others continue its stream; ``params``
    override the spec as for gymnasium.make. The same episodes as stepping
    ``PolabEnv.heuristic_action()`` from Python, without the GIL and Python per step.
    """
    totals = _native.heuristic_episodes(env_id, episodes, seed, params_json(env_id, params))
    return [Episode(*episode) for episode in totals]


def register() -> None:
    """Registers every native id as ``polab/<ID>`` with Gymnasium; importing the package does.

    polab's environments truncate at their own time limit, so Gymnasium adds no TimeLimit
    wrapper unless gymnasium.make is given ``max_episode_steps``.
    """
    for env_id in ids():
        gymnasium.register(
            id=f"{NAMESPACE}/{env_id}",
            entry_point="polab_envs._env:PolabEnv",
            kwargs={"env_id": env_id},
        )


register()
