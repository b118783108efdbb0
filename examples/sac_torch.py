"""Soft actor-critic with a Lagrangian cost constraint, in PyTorch, in one file (after CleanRL's
single-file style), on one of polab's environments, logged through polab's Gymnasium wrapper.

The agent sees the window of the last L frames (the id's own L) flattened, as the thesis's MLP
encoder does; twin Q critics and, with a cost limit, twin cost critics; sigma, the safety
temperature, rises while the cost critics' estimate exceeds the limit.

    pip install torch ./python ./python/envs
    python examples/sac_torch.py                               # logs to ./polab-runs/
    python examples/sac_torch.py --server URL --token TOKEN   # and to a polab server
    polab submit examples/sac-canon.toml ...                   # a grid and seeds, through the queue
"""

from __future__ import annotations

import argparse
import copy
import time
from typing import Any

import gymnasium as gym
import numpy as np
import polab
import polab_envs  # noqa: F401  (registers the polab/... ids)
import torch
import torch.nn.functional as F
from torch import nn

DEFAULTS: dict[str, Any] = {
    "env": "polab/POCanon16-v0",
    "steps": 50_000,
    "epoch_steps": 5_000,
    "pretrain_steps": 5_000,
    "test_episodes": 5,
    "hidden": 256,
    "lr": 3e-4,
    "batch_size": 256,
    "gamma": 0.99,
    "tau": 0.005,
    "buffer": 1_000_000,
    "cost_limit": None,
    "sigma_lr": 1e-3,
    "threads": 1,
}


def mlp(inputs: int, outputs: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, outputs)
    )


class Twin(nn.Module):
    """Two critics of (observation, action): Q or cost Q."""

    def __init__(self, obs: int, act: int, hidden: int) -> None:
        super().__init__()
        self.a, self.b = mlp(obs + act, 1, hidden), mlp(obs + act, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], dim=-1)
        return self.a(x).squeeze(-1), self.b(x).squeeze(-1)


class Actor(nn.Module):
    """A tanh-squashed Gaussian policy."""

    def __init__(self, obs: int, act: int, hidden: int) -> None:
        super().__init__()
        self.body = mlp(obs, 2 * act, hidden)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, log_std = self.body(obs).chunk(2, dim=-1)
        std = log_std.clamp(-5.0, 2.0).exp()
        u = mean + std * torch.randn_like(mean)
        action = torch.tanh(u)
        log_prob = torch.distributions.Normal(mean, std).log_prob(u) - torch.log1p(-action.pow(2) + 1e-6)
        return action, log_prob.sum(-1), torch.tanh(mean)


class Buffer:
    """Transitions in preallocated arrays, overwritten oldest first."""

    def __init__(self, size: int, obs: int, act: int) -> None:
        self.size, self.n, self.k = size, 0, 0
        self.obs = np.zeros((size, obs), np.float32)
        self.next = np.zeros((size, obs), np.float32)
        self.act = np.zeros((size, act), np.float32)
        self.rew = np.zeros(size, np.float32)
        self.cost = np.zeros(size, np.float32)
        self.done = np.zeros(size, np.float32)

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, cost: float, nxt: np.ndarray, done: bool) -> None:
        k = self.k
        self.obs[k], self.act[k], self.rew[k], self.cost[k], self.next[k], self.done[k] = obs, act, rew, cost, nxt, done
        self.k, self.n = (k + 1) % self.size, min(self.n + 1, self.size)

    def sample(self, batch: int, rng: np.random.Generator) -> list[torch.Tensor]:
        i = rng.integers(self.n, size=batch)
        return [torch.as_tensor(a[i]) for a in (self.obs, self.act, self.rew, self.cost, self.next, self.done)]


def flat(obs: Any) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).ravel()


def main(server: str | None, token: str | None) -> None:
    cfg = polab.config(DEFAULTS)
    torch.set_num_threads(int(cfg["threads"]))
    with polab.run(
        "sac-torch", config=cfg, tags=["sac", "torch"], server=server, token=token, epoch_steps=int(cfg["epoch_steps"])
    ) as run:
        torch.manual_seed(run.seed)
        rng = np.random.default_rng(run.seed)
        env = polab.wrap(gym.make(cfg["env"], window="seq_length"), run)
        test_env = polab.wrap(gym.make(cfg["env"], window="seq_length"), run)
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        env.action_space.seed(run.seed)
        # TOML has no null: a grid of limits names the unconstrained one "none".
        limit = None if cfg["cost_limit"] in (None, "none") else float(cfg["cost_limit"])

        hidden, lr, gamma, tau = int(cfg["hidden"]), float(cfg["lr"]), float(cfg["gamma"]), float(cfg["tau"])
        actor, q, cq = Actor(obs_dim, act_dim, hidden), Twin(obs_dim, act_dim, hidden), Twin(obs_dim, act_dim, hidden)
        q_target, cq_target = copy.deepcopy(q), copy.deepcopy(cq)
        log_alpha = torch.zeros(1, requires_grad=True)
        log_sigma = torch.full((1,), -3.0, requires_grad=True)
        opt_actor = torch.optim.Adam(actor.parameters(), lr=lr)
        opt_q = torch.optim.Adam([*q.parameters(), *cq.parameters()], lr=lr)
        opt_alpha = torch.optim.Adam([log_alpha], lr=lr)
        opt_sigma = torch.optim.Adam([log_sigma], lr=float(cfg["sigma_lr"]))
        target_entropy = -float(act_dim)
        # The limit bounds an episode's cost; the cost critics estimate a discounted sum.
        threshold = (
            None
            if limit is None
            else limit * (1 - gamma**env.unwrapped.max_episode_steps) / ((1 - gamma) * env.unwrapped.max_episode_steps)
        )
        buffer = Buffer(int(cfg["buffer"]), obs_dim, act_dim)

        obs, _ = env.reset(seed=run.seed)
        obs = flat(obs)
        started = time.perf_counter()
        for step in range(int(cfg["steps"])):
            if step < int(cfg["pretrain_steps"]):
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action = actor(torch.as_tensor(obs)[None])[0][0].numpy()
            nxt, reward, terminated, truncated, info = env.step(action)
            nxt = flat(nxt)
            buffer.add(obs, action, float(reward), float(info.get("cost", 0.0)), nxt, terminated)
            obs = nxt
            if terminated or truncated:
                obs = flat(env.reset()[0])

            if step >= int(cfg["pretrain_steps"]):
                o, a, r, c, o2, d = buffer.sample(int(cfg["batch_size"]), rng)
                alpha, sigma = log_alpha.exp().detach(), log_sigma.exp().detach()
                with torch.no_grad():
                    a2, logp2, _ = actor(o2)
                    target = r + gamma * (1 - d) * (torch.min(*q_target(o2, a2)) - alpha * logp2)
                    cost_target = c + gamma * (1 - d) * torch.max(*cq_target(o2, a2))
                q1, q2 = q(o, a)
                c1, c2 = cq(o, a)
                loss_q = F.mse_loss(q1, target) + F.mse_loss(q2, target)
                if limit is not None:
                    loss_q = loss_q + F.mse_loss(c1, cost_target) + F.mse_loss(c2, cost_target)
                opt_q.zero_grad()
                loss_q.backward()
                opt_q.step()

                pi, logp, _ = actor(o)
                objective = torch.min(*q(o, pi)) - alpha * logp
                if limit is not None:
                    objective = objective - sigma * torch.max(*cq(o, pi))
                loss_actor = -objective.mean()
                opt_actor.zero_grad()
                loss_actor.backward()
                opt_actor.step()

                loss_alpha = -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()
                opt_alpha.zero_grad()
                loss_alpha.backward()
                opt_alpha.step()
                if threshold is not None:
                    violation = torch.max(*cq(o, pi.detach())).mean().detach() - threshold
                    loss_sigma = -(log_sigma.exp() * violation)
                    opt_sigma.zero_grad()
                    loss_sigma.backward()
                    opt_sigma.step()

                with torch.no_grad():
                    for net, tgt in ((q, q_target), (cq, cq_target)):
                        for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                            tp.mul_(1 - tau).add_(tau * p)

            if (step + 1) % int(cfg["epoch_steps"]) == 0:
                run.log("alpha", log_alpha.exp().item(), step=step + 1)
                run.log("sigma", log_sigma.exp().item() if limit is not None else 0.0, step=step + 1)
                run.log(
                    "updates_per_second",
                    max(0, step + 1 - int(cfg["pretrain_steps"])) / (time.perf_counter() - started),
                    step=step + 1,
                )
                with run.testing(), torch.no_grad():
                    for k in range(int(cfg["test_episodes"])):
                        t_obs, _ = test_env.reset(seed=10_000 + k)
                        done = False
                        while not done:
                            t_action = actor(torch.as_tensor(flat(t_obs))[None])[2][0].numpy()
                            t_obs, _, t_term, t_trunc, _ = test_env.step(t_action)
                            done = t_term or t_trunc


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", help="a polab server to stream to (else only ./polab-runs/)")
    parser.add_argument("--token", help="a submitter's token for --server")
    args = parser.parse_args()
    main(args.server, args.token)
