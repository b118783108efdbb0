"""Steps per second from Python: polab's environments (the polab-envs wheel) against Gymnasium's.

Each environment is made with gymnasium.make (its default wrappers included) and stepped with
the same random actions, drawn up front from a fixed seed (scaled to each action space), resetting
whenever an episode ends; the best of --repeats runs counts. Usage, from a virtualenv with
gymnasium, polab's package and a release build of the wheel installed (python/envs/README.md);
the last rows time the same loops through polab's wrapper, recording into a run (no server):

    python bench/python_envs.py [--steps 100000] [--repeats 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import polab
import polab_envs
from numpy.typing import NDArray

# (label, id, gymnasium.make's keyword arguments, whether polab.wrap records it into a run of its
# own, with no server); the first row is the baseline of the ratios.
CASES: list[tuple[str, str, dict[str, Any], bool]] = [
    ("Gymnasium Pendulum-v1", "Pendulum-v1", {}, False),
    ("polab/Pendulum-v1", "polab/Pendulum-v1", {}, False),
    ("polab/POCanon16-v0", "polab/POCanon16-v0", {}, False),
    ("polab/POCanon16-v0, window=16", "polab/POCanon16-v0", {"window": "seq_length"}, False),
    ("polab/POCanon16-v0 in polab.wrap", "polab/POCanon16-v0", {}, True),
    ("Gymnasium Pendulum-v1 in polab.wrap", "Pendulum-v1", {}, True),
]


def steps_per_second(env: gymnasium.Env[Any, Any], unit_actions: NDArray[np.float32]) -> float:
    """Steps per second of one run of ``unit_actions`` (in [-1, 1]) scaled to the action space."""
    space = env.action_space
    assert isinstance(space, gymnasium.spaces.Box)
    actions = (space.low + (unit_actions + 1.0) * 0.5 * (space.high - space.low)).astype(space.dtype)
    env.reset(seed=0)
    started = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - started)


def main() -> None:
    """Runs every case and prints the table."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000, help="steps per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per environment")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random actions")
    args = parser.parse_args()
    rows = []
    for label, env_id, kwargs, wrapped in CASES:
        env = gymnasium.make(env_id, **kwargs)
        shape = (args.steps, *env.action_space.shape)
        # The same draws for every case: both Pendulums get the same actions.
        unit = np.random.default_rng(args.seed).uniform(-1.0, 1.0, shape).astype(np.float32)
        with tempfile.TemporaryDirectory() as directory:
            run = polab.run(label, directory=Path(directory) / "run") if wrapped else None
            measured = polab.wrap(env, run) if run is not None else env
            best = max(steps_per_second(measured, unit) for _ in range(args.repeats))
            if run is not None:
                run.close()
        rows.append((label, best))
        env.close()
    print(
        f"Python {platform.python_version()}, gymnasium {gymnasium.__version__}, "
        f"numpy {np.__version__}, {len(polab_envs.ids())} polab ids; "
        f"{args.steps} random steps, best of {args.repeats}"
    )
    width = max(len(label) for label, _ in rows)
    print(f"| {'environment':<{width}} | steps/s | vs Gymnasium |")
    print(f"|{'-' * (width + 2)}|--------:|-------------:|")
    baseline = rows[0][1]
    for label, rate in rows:
        print(f"| {label:<{width}} | {rate:7.0f} | {rate / baseline:11.2f}x |")


if __name__ == "__main__":
    main()
