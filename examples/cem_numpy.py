"""A learner of one's own, run through polab: the cross-entropy method over linear policies, in
NumPy, on one of polab's environments, logged by polab's Gymnasium wrapper.

By hand (logs to ./polab-runs/, and to a server if given):

    python examples/cem_numpy.py
    python examples/cem_numpy.py --server http://127.0.0.1:8080 --token SUBMITTER_TOKEN

Through the queue, over a grid and seeds (a worker runs this file as each job's command):

    polab submit examples/cem.toml --server ... --token ...
    polab work --server ... --token WORKER_TOKEN

Each generation samples `population` policies around the mean, runs one training episode with
each, and moves the mean to the `elite` best; after every generation, `test_episodes`
deterministic episodes of the mean policy are test episodes. A step's cost is the
environment's `info["cost"]`, and a cost limit, when set, penalises a policy's return by its
cost above the limit (the thesis's constraint, crudely, for a search without gradients).
"""

from __future__ import annotations

import argparse
from typing import Any

import gymnasium as gym
import numpy as np
import polab
import polab_envs  # noqa: F401  (registers the polab/... ids)

DEFAULTS: dict[str, Any] = {
    "env": "polab/POCanon16-v0",
    # An epoch of whole generations (population x max_episode_steps steps), so that each epoch
    # holds the test episodes that follow its last generation.
    "steps": 19_200,
    "epoch_steps": 3_200,
    "population": 8,
    "elite": 2,
    "init_std": 0.5,
    "min_std": 0.05,
    "test_episodes": 2,
    "cost_limit": None,
    "max_episode_steps": 200,
}


def episode(env: gym.Env[Any, Any], weights: np.ndarray, seed: int | None = None) -> tuple[float, float]:
    """One episode of the linear policy tanh(W [obs, 1]); its return and cost."""
    obs, _ = env.reset(seed=seed)
    ret, cost, done = 0.0, 0.0, False
    while not done:
        features = np.append(np.asarray(obs, dtype=np.float64).ravel(), 1.0)
        action = np.tanh(weights @ features).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        cost += float(info.get("cost", 0.0))
        done = terminated or truncated
    return ret, cost


def main(server: str | None, token: str | None) -> None:
    # Under a worker, the job's settings override the defaults (and server and token come
    # from the job); by hand, the defaults are the run's settings.
    cfg = polab.config(DEFAULTS)
    epoch_steps = int(cfg["epoch_steps"])
    with polab.run(
        "cem", config=cfg, tags=["cem", "numpy"], server=server, token=token, epoch_steps=epoch_steps
    ) as run:
        base = gym.make(cfg["env"], max_episode_steps=int(cfg["max_episode_steps"]))
        env = polab.wrap(base, run)
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        rng = np.random.default_rng(run.seed)
        env.action_space.seed(run.seed)
        mean = np.zeros((act_dim, obs_dim + 1))
        std = np.full_like(mean, float(cfg["init_std"]))
        # TOML has no null: a grid of limits names the unconstrained one "none".
        limit = None if cfg["cost_limit"] in (None, "none") else float(cfg["cost_limit"])
        generation = 0
        while run.steps < int(cfg["steps"]):
            candidates = mean + std * rng.standard_normal((int(cfg["population"]), *mean.shape))
            scores = []
            for weights in candidates:
                ret, cost = episode(env, weights, seed=int(rng.integers(2**31)))
                penalty = max(0.0, cost - limit) if limit is not None else 0.0
                scores.append(ret - penalty)
            elite = candidates[np.argsort(scores)[-int(cfg["elite"]) :]]
            mean = elite.mean(axis=0)
            std = np.maximum(elite.std(axis=0), float(cfg["min_std"]))
            generation += 1
            run.log("cem/std", float(std.mean()), step=run.steps)
            with run.testing():
                for k in range(int(cfg["test_episodes"])):
                    episode(env, mean, seed=10_000 + k)
        run.log("cem/generations", float(generation))
        env.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", help="a polab server to stream to (else only ./polab-runs/)")
    parser.add_argument("--token", help="a submitter's token for --server")
    args = parser.parse_args()
    main(args.server, args.token)
