"""polab from Python: a client of polab's server and a Gymnasium wrapper that logs runs to it.

client = polab.Client("http://127.0.0.1:8080", token)
policy = polab.load_policy(client.download_policy(execution_id, "policy.tar"))
with polab.run(name="sac", config={"lr": 3e-4}, server=..., token=...) as run:
    env = polab.wrap(gymnasium.make("Pendulum-v1"), run)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .client import Client, Filters
from .errors import (
    BadRequest,
    Busy,
    Corrupt,
    Fenced,
    Forbidden,
    NotFound,
    PolabError,
    ServerError,
    Unauthorized,
    Unreachable,
)
from .policy import Policy, load_policy
from .tracking import Run, Terminated, config, run

if TYPE_CHECKING:
    import gymnasium

    from .wrapper import ActT, Cost, Logged, ObsT


def wrap(env: gymnasium.Env[ObsT, ActT], run: Run, cost: Cost | None = None) -> Logged[ObsT, ActT]:
    """``env`` with its episodes recorded into ``run`` (see :func:`polab.wrapper.wrap`); the
    only part of polab that needs Gymnasium."""
    try:
        from .wrapper import wrap
    except ModuleNotFoundError as e:
        if e.name != "gymnasium":
            raise
        raise ImportError("polab.wrap needs Gymnasium: pip install 'polab[gymnasium]'") from e

    return wrap(env, run, cost)


__all__ = [
    "BadRequest",
    "Busy",
    "Client",
    "Corrupt",
    "Fenced",
    "Filters",
    "Forbidden",
    "NotFound",
    "PolabError",
    "Policy",
    "Run",
    "ServerError",
    "Terminated",
    "Unauthorized",
    "Unreachable",
    "config",
    "load_policy",
    "run",
    "wrap",
]
