"""The Gymnasium wrapper: any environment, its episodes recorded into a :class:`~polab.Run`.

This module alone needs Gymnasium (``pip install 'polab[gymnasium]'``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat, TypeVar

import gymnasium

from .tracking import Run

ObsT = TypeVar("ObsT")
ActT = TypeVar("ActT")

Cost = Callable[[Any, float, bool, bool, dict[str, Any]], float]
"""A step's cost from ``(obs, reward, terminated, truncated, info)``."""


def info_cost(
    obs: Any, reward: float, terminated: bool, truncated: bool, info: dict[str, Any]
) -> float:
    """The cost as Safety-Gymnasium reports it: ``info["cost"]``, 0 where absent."""
    return float(info.get("cost", 0.0))


class Logged(gymnasium.Wrapper[ObsT, ActT, ObsT, ActT]):
    """Records every step's reward and cost and every finished episode's return, cost and
    length into ``run`` (each point carries the seconds since the run started): training
    episodes one by one, test episodes (those inside ``run.testing()``) per epoch."""

    def __init__(self, env: gymnasium.Env[ObsT, ActT], run: Run, cost: Cost | None = None) -> None:
        super().__init__(env)
        self.run = run
        self.cost = cost or info_cost
        self._return = 0.0
        self._cost = 0.0
        self._length = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsT, dict[str, Any]]:
        # An episode cut short by a reset is not an episode: it is not recorded.
        self._return, self._cost, self._length = 0.0, 0.0, 0
        return super().reset(seed=seed, options=options)

    def step(self, action: ActT) -> tuple[ObsT, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        cost = float(self.cost(obs, float(reward), terminated, truncated, info))
        self._return += float(reward)
        self._cost += cost
        self._length += 1
        self.run.step(float(reward), cost)
        if terminated or truncated:
            self.run.episode(self._return, self._cost, self._length)
            self._return, self._cost, self._length = 0.0, 0.0, 0
        return obs, reward, terminated, truncated, info


def wrap(env: gymnasium.Env[ObsT, ActT], run: Run, cost: Cost | None = None) -> Logged[ObsT, ActT]:
    """``env``, its episodes recorded into ``run``. The cost of a step is ``info["cost"]``
    unless ``cost(obs, reward, terminated, truncated, info)`` says otherwise."""
    return Logged(env, run, cost)
