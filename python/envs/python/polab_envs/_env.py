"""The Gymnasium environment around a native polab environment."""

from __future__ import annotations

import json
from typing import Any, ClassVar, Literal

import gymnasium
import numpy as np
from numpy.typing import NDArray

from polab_envs import _native

Observation = NDArray[np.float32]
Action = NDArray[np.float32]


def _to_json(value: object) -> object:
    """NumPy scalars (a parameter from a NumPy grid, say) as the Python numbers they hold."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not a JSON value")


def params_json(env_id: str, params: dict[str, Any]) -> str:
    """The overrides of ``env_id``'s spec as the JSON object the native module reads."""
    try:
        return json.dumps(params, default=_to_json)
    except TypeError as error:
        raise ValueError(f"parameters of `{env_id}` must be JSON values: {error}") from error


class PolabEnv(gymnasium.Env[Observation, Action]):
    """A polab environment as a Gymnasium environment.

    Made by ``gymnasium.make("polab/<ID>", ...)`` once ``polab_envs`` is imported. Keyword
    arguments other than ``window`` and ``render_mode`` override the id's spec: ``seq_length``
    (L) and a parameter of its kind by name (``polab_envs.spec(id)["params"]`` lists them with
    their values). ``max_episode_steps`` is gymnasium.make's own, its TimeLimit wrapper; polab's
    time limit (``max_episode_steps`` of the spec) truncates episodes by itself.

    Observations are float32: the newest frame, shape ``(frame_dim,)``, or with ``window=W`` the
    last W frames, shape ``(W, frame_dim)``, oldest first and zeros before the episode's first
    frame; ``window="seq_length"`` takes W = L, the window polab's agent and heuristic see.
    Actions are float32 in ``[-1, 1]^n`` (clipped). ``info["cost"]`` is the step's safety cost.
    """

    # An SVG frame has no playback rate of its own: 20 per second is Pendulum's (dt = 0.05 s).
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["svg"], "render_fps": 20}

    def __init__(
        self,
        env_id: str,
        window: int | Literal["seq_length"] = 1,
        render_mode: str | None = None,
        **params: Any,  # noqa: ANN401 (a parameter is any JSON value)
    ) -> None:
        """Builds the native id ``env_id``; see the class for the arguments."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        if window == "seq_length":
            frames = None
        elif isinstance(window, int) and not isinstance(window, bool):
            frames = window
        else:
            raise ValueError(f'window must be an int or "seq_length", got {window!r}')
        if frames is not None and frames < 1:
            raise ValueError("window must be at least 1 (1: single frames)")
        self._native = _native.Env(env_id, params_json(env_id, params), frames)
        self.render_mode = render_mode
        low = np.asarray(self._native.frame_low, dtype=np.float32)
        high = np.asarray(self._native.frame_high, dtype=np.float32)
        if self._native.window == 1:
            self._shape: tuple[int, ...] = low.shape
        else:
            # The padding before an episode's first frame is zeros: the bounds include zero.
            self._shape = (self._native.window, low.shape[0])
            low = np.minimum(np.broadcast_to(low, self._shape), 0.0)
            high = np.maximum(np.broadcast_to(high, self._shape), 0.0)
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(
            -1.0, 1.0, shape=(self._native.action_dim,), dtype=np.float32
        )

    @property
    def polab_id(self) -> str:
        """polab's id of the environment (without the ``polab/`` namespace)."""
        return self._native.id

    @property
    def seq_length(self) -> int:
        """L, the id's window: what its heuristic reads and its agent sees by default."""
        return self._native.seq_length

    @property
    def max_episode_steps(self) -> int | None:
        """polab's own time limit, after which ``truncated`` is true; None when it has none."""
        return self._native.max_episode_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Starts an episode; the same seed gives the same episode for the same actions.

        Without a seed the environment's generator goes on, so consecutive episodes differ.
        """
        super().reset(seed=seed)
        obs = np.empty(self._shape, dtype=np.float32)
        self._native.reset(seed, obs)
        return obs, {}

    def step(self, action: Action) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        """Applies ``action``; the info holds the step's safety ``cost``."""
        obs = np.empty(self._shape, dtype=np.float32)
        reward, cost, terminated, truncated = self._native.step(
            np.ascontiguousarray(action, dtype=np.float32), obs
        )
        return obs, reward, terminated, truncated, {"cost": cost}

    def heuristic_action(self) -> Action:
        """The action of the id's heuristic controller for the current observation.

        The controller reads the last L frames whatever ``window`` is, and may keep state
        between steps, so call it once per step, between ``reset``/``step`` and the next step.
        """
        action = np.empty(self.action_space.shape, dtype=np.float32)
        self._native.heuristic_action(action)
        return action

    def render(self) -> str | None:
        """With ``render_mode="svg"``, the current state as a standalone SVG document."""
        if self.render_mode is None:
            return None
        return self._native.render_svg()
