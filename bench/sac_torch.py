#!/usr/bin/env python3
"""PyTorch reference for `polab bench agents`: the same networks, losses and update as polab's
safety-aware SAC (crates/agents/src/{sac,networks,encoder,duals,target}.rs), timed on the CPU.

One JSON line per cell on stdout, with the fields `polab bench agents --json` prints, so that
`scripts/bench-agents` can put the two side by side. Parameter counts are printed too: equal
counts are the check that the networks are the same.

What is mirrored, and why it matters for the timing:
- every network is a sequence part (flattened window, LSTM/GRU last output, or "wide"
  multi-head self-attention with a fixed sinusoidal position table) and then `layers` dense
  ReLU layers of `hidden`, then a linear output; critics join the action after the sequence part;
- one update computes every loss from the parameters as they were before the step (targets
  without a graph, twin critics, twin cost critics under a cost limit, the actor against frozen
  critics), then steps Adam on each network, the scalar duals alpha and sigma in plain floats,
  and Polyak-averages the targets;
- each loss is read back as a Python float (polab checks each for finiteness), as are the
  batch means polab reads for its statistics.
Not mirrored: weight initialisation (PyTorch's defaults; Burn uses Xavier normal for recurrent
layers), which does not change the amount of work.
"""

import argparse
import json
import math
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def sinusoidal_table(length, dim):
    """Vaswani et al.'s table, `[length, dim]`, as encoder.rs builds it (odd `dim` allowed)."""
    table = torch.empty(length, dim)
    for pos in range(length):
        for i in range(dim):
            rate = 10_000.0 ** ((2 * (i // 2)) / dim)
            angle = pos / rate
            table[pos, i] = math.sin(angle) if i % 2 == 0 else math.cos(angle)
    return table


class WideAttention(nn.Module):
    """Self-attention whose every head is as wide as a frame: `H -> 3 C H`, then `C H -> H`."""

    def __init__(self, length, dim, heads, residual=False):
        super().__init__()
        self.heads, self.residual = heads, residual
        self.qkv = nn.Linear(dim, 3 * heads * dim)
        self.output = nn.Linear(heads * dim, dim)
        # A constant, not a parameter (polab's `fixed_position`).
        self.register_buffer("position", sinusoidal_table(length, dim), persistent=False)

    def forward(self, window):
        batch, length, dim = window.shape
        heads = self.heads
        x = window + self.position
        qkv = self.qkv(x).reshape(batch, length, 3 * heads, dim).transpose(1, 2)
        q, k, v = qkv[:, :heads], qkv[:, heads : 2 * heads], qkv[:, 2 * heads :]
        scores = q @ k.transpose(2, 3) / math.sqrt(dim)
        attended = torch.softmax(scores, dim=3) @ v  # [B, C, L, H]
        merged = attended.transpose(1, 2).reshape(batch, length, heads * dim)
        out = self.output(merged).flatten(1)
        return torch.cat([out, window.flatten(1)], 1) if self.residual else out


class Network(nn.Module):
    """Sequence part, then dense ReLU layers; `joined` inputs (the action) enter in between."""

    def __init__(self, kind, length, dim, joined, output, hidden, layers, heads):
        super().__init__()
        self.kind = kind
        if kind == "mlp":
            self.sequence, features = None, length * dim
        elif kind == "lstm":
            self.sequence, features = nn.LSTM(dim, hidden, batch_first=True), hidden
        elif kind == "gru":
            self.sequence, features = nn.GRU(dim, hidden, batch_first=True), hidden
        elif kind == "attention":
            self.sequence, features = WideAttention(length, dim, heads), length * dim
        else:
            raise ValueError(f"`{kind}` is not an encoder (mlp, lstm, gru, attention)")
        width, stack = features + joined, []
        for _ in range(layers):
            stack += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        stack.append(nn.Linear(width, output))
        self.head = nn.Sequential(*stack)

    def forward(self, window, joined=None):
        if self.kind == "mlp":
            features = window.flatten(1)
        elif self.kind in ("lstm", "gru"):
            features = self.sequence(window)[0][:, -1]
        else:
            features = self.sequence(window)
        if joined is not None:
            features = torch.cat([features, joined], 1)
        return self.head(features)


def squashed_gaussian(mean, log_std, noise):
    """`tanh(mean + std noise)` and its log-density, in networks.rs's numerically stable form."""
    u = mean + log_std.exp() * noise
    gaussian = -0.5 * noise.pow(2) - log_std - LOG_SQRT_2PI
    log_jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return u.tanh(), (gaussian - log_jacobian).sum(1, keepdim=True)


class Actor(nn.Module):
    def __init__(self, kind, length, dim, action, hidden, layers, heads):
        super().__init__()
        self.action = action
        self.net = Network(kind, length, dim, 0, 2 * action, hidden, layers, heads)

    def sample(self, window, noise):
        out = self.net(window)
        mean = out[:, : self.action]
        log_std = out[:, self.action :].clamp(LOG_STD_MIN, LOG_STD_MAX)
        return squashed_gaussian(mean, log_std, noise)


class TwinQ(nn.Module):
    def __init__(self, kind, length, dim, action, hidden, layers, heads):
        super().__init__()
        self.q1 = Network(kind, length, dim, action, 1, hidden, layers, heads)
        self.q2 = Network(kind, length, dim, action, 1, hidden, layers, heads)

    def forward(self, window, action):
        return self.q1(window, action), self.q2(window, action)


class ScalarAdam:
    """duals.rs's Adam for one float, PyTorch's defaults."""

    def __init__(self):
        self.m = self.v = 0.0
        self.t = 0

    def step(self, grad, lr):
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * grad
        self.v = 0.999 * self.v + 0.001 * grad * grad
        m_hat = self.m / (1.0 - 0.9**self.t)
        v_hat = self.v / (1.0 - 0.999**self.t)
        return -lr * m_hat / (math.sqrt(v_hat) + 1e-8)


def discounted_limit(d, gamma, horizon):
    return d / horizon * (1.0 - gamma**horizon) / (1.0 - gamma)


def count(module):
    return sum(p.numel() for p in module.parameters())


class Frozen:
    """Critics the actor's loss reads without training them: gradients reach the action only
    (polab's `no_grad()` clone), so no weight gradient of theirs is computed."""

    def __init__(self, *modules):
        self.params = [p for m in modules if m is not None for p in m.parameters()]

    def __enter__(self):
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *_):
        for p in self.params:
            p.requires_grad_(True)


class Sac:
    """SacConfig::default() but for what the bench sets (batch, encoder kind, hidden, heads,
    a cost limit of 10 when constrained)."""

    def __init__(self, kind, length, obs, action, hidden, heads, constrained, horizon, layers=2):
        self.gamma, self.tau, self.lr = 0.99, 0.005, 1e-3
        self.action = action
        build = lambda cls: cls(kind, length, obs, action, hidden, layers, heads)  # noqa: E731
        adam = lambda m: torch.optim.Adam(m.parameters(), lr=self.lr, eps=1e-8)  # noqa: E731
        self.actor, self.critic = build(Actor), build(TwinQ)
        self.target = build(TwinQ)
        self.target.load_state_dict(self.critic.state_dict())
        self.target.requires_grad_(False)
        self.actor_optim, self.critic_optim = adam(self.actor), adam(self.critic)
        self.log_alpha, self.alpha_adam, self.target_entropy = 0.0, ScalarAdam(), -float(action)
        self.alpha_lr = 1e-3
        self.cost = None
        if constrained:
            critic, target = build(TwinQ), build(TwinQ)
            target.load_state_dict(critic.state_dict())
            target.requires_grad_(False)
            self.cost = {
                "critic": critic,
                "target": target,
                "optim": adam(critic),
                "sigma": 0.0,
                "sigma_lr": 1e-3,
                "threshold": discounted_limit(10.0, self.gamma, horizon),
            }
        self._pairs = {}

    def param_counts(self):
        cost = count(self.cost["critic"]) if self.cost else 0
        return {"actor": count(self.actor), "critics": count(self.critic), "cost_critics": cost}

    def _polyak(self, target, online):
        pair = self._pairs.setdefault(id(target), (list(target.parameters()), list(online.parameters())))
        torch._foreach_lerp_(pair[0], pair[1], self.tau)

    @torch.no_grad()
    def act(self, window):
        return self.actor.sample(window, torch.randn(window.shape[0], self.action))[0]

    def update(self, b):
        rows, alpha, gamma = b["window"].shape[0], math.exp(self.log_alpha), self.gamma
        cost = self.cost
        check = lambda which, v: v if math.isfinite(v) else sys.exit(f"{which} loss is {v}")  # noqa: E731
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(b["next_window"], torch.randn(rows, self.action))
            t1, t2 = self.target(b["next_window"], next_action)
            y = b["reward"] + b["not_done"] * gamma * (torch.min(t1, t2) - alpha * next_log_prob)
        q1, q2 = self.critic(b["window"], b["action"])
        q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        check("critic", q_loss.item())
        if cost:
            with torch.no_grad():
                c1, c2 = cost["target"](b["next_window"], next_action)
                yc = b["cost"] + b["not_done"] * gamma * torch.max(c1, c2)
            qc1, qc2 = cost["critic"](b["window"], b["action"])
            cost_loss = (qc1 - yc).pow(2).mean() + (qc2 - yc).pow(2).mean()
            check("cost critic", cost_loss.item())
        with Frozen(self.critic, cost and cost["critic"]):
            action, log_prob = self.actor.sample(b["window"], torch.randn(rows, self.action))
            p1, p2 = self.critic(b["window"], action)
            q_pi = torch.min(p1, p2)
            actor_loss = alpha * log_prob - q_pi
            if cost:
                c1, c2 = cost["critic"](b["window"], action)
                cost_pi = torch.max(c1, c2)
                actor_loss = actor_loss + cost["sigma"] * cost_pi
            actor_loss = actor_loss.mean()
        check("actor", actor_loss.item())
        # Every loss was computed before any step, as in polab; backward all, then step all.
        for optim in (self.critic_optim, self.actor_optim, cost and cost["optim"]):
            if optim:
                optim.zero_grad(set_to_none=True)
        q_loss.backward()
        actor_loss.backward()
        if cost:
            cost_loss.backward()
        self.critic_optim.step()
        self.actor_optim.step()
        mean_log_prob = log_prob.detach().mean().item()
        grad = -(mean_log_prob + self.target_entropy)
        self.log_alpha = max(self.log_alpha + self.alpha_adam.step(grad, self.alpha_lr), -30.0)
        with torch.no_grad():
            self._polyak(self.target, self.critic)
        stats = {"q_mean": q_pi.detach().mean().item()}
        if cost:
            cost["optim"].step()
            cost_q_mean = cost_pi.detach().mean().item()
            cost["sigma"] = max(cost["sigma"] + cost["sigma_lr"] * (cost_q_mean - cost["threshold"]), 0.0)
            with torch.no_grad():
                self._polyak(cost["target"], cost["critic"])
            stats["cost_q_mean"] = cost_q_mean
        return stats


def random_batch(rows, length, obs, action, generator):
    """A batch of polab's shapes: windows `[rows, L, H]`, actions in (-1, 1), columns `[rows, 1]`."""
    g = generator
    return {
        "window": torch.randn(rows, length, obs, generator=g),
        "next_window": torch.randn(rows, length, obs, generator=g),
        "action": torch.rand(rows, action, generator=g) * 2 - 1,
        "reward": torch.randn(rows, 1, generator=g),
        "cost": (torch.rand(rows, 1, generator=g) < 0.1).float(),
        "not_done": (torch.rand(rows, 1, generator=g) > 0.001).float(),
    }


def synchronize(device: str) -> None:
    """Waits for the device's queued work, so that a timing ends when the work does."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def ints(text):
    return [int(v) for v in text.split(",") if v]


def flags(text):
    words = {"no": False, "false": False, "yes": True, "true": True}
    return [words[v.strip().lower()] for v in text.split(",") if v]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--obs", type=int, default=3, help="features per frame H (POCanon: 3)")
    p.add_argument("--action", type=int, default=1, help="action components |A| (POCanon: 1)")
    p.add_argument("--env-dims", help="H,A (overrides --obs and --action)")
    p.add_argument("--horizon", type=int, default=1000, help="episode steps (cost threshold)")
    p.add_argument("--encoders", default="mlp,lstm,gru,attention")
    p.add_argument("--lengths", type=ints, default=ints("2,4,8,16,32,40"))
    p.add_argument("--constrained", type=flags, default=flags("no,yes"))
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--heads", type=int, default=2)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--updates", type=int, default=20, help="timed updates per cell, after 3")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device the networks and batches live on (cpu, cuda)")
    args = p.parse_args()
    if args.env_dims:
        args.obs, args.action = ints(args.env_dims)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    torch.set_default_device(args.device)
    generator = torch.Generator(device=args.device).manual_seed(args.seed)
    for kind in args.encoders.split(","):
        for length in args.lengths:
            for constrained in args.constrained:
                sac = Sac(kind, length, args.obs, args.action, args.hidden, args.heads, constrained, args.horizon)
                batches = [
                    random_batch(args.batch, length, args.obs, args.action, generator)
                    for _ in range(min(args.updates + 3, 8))
                ]
                seconds = []
                for i in range(args.updates + 3):
                    batch = batches[i % len(batches)]
                    started = time.perf_counter()
                    sac.update(batch)
                    synchronize(args.device)
                    if i >= 3:
                        seconds.append(time.perf_counter() - started)
                update = sum(seconds) / len(seconds)
                window = torch.randn(1, length, args.obs, generator=generator)
                acts = 200
                started = time.perf_counter()
                for _ in range(acts):
                    sac.act(window)
                synchronize(args.device)
                act = (time.perf_counter() - started) / acts
                counts = sac.param_counts()
                counts["total"] = sum(counts.values())
                print(
                    json.dumps(
                        {
                            "impl": "torch",
                            "device": args.device,
                            "torch": torch.__version__,
                            "threads": torch.get_num_threads(),
                            "encoder": kind,
                            "L": length,
                            "constrained": constrained,
                            "hidden": args.hidden,
                            "heads": args.heads,
                            "batch": args.batch,
                            "obs": args.obs,
                            "action": args.action,
                            "updates": args.updates,
                            "updates_per_s": 1.0 / update,
                            "act_us": act * 1e6,
                            # Acting plus one update per step, without an environment (it is polab's).
                            "steps_per_s": 1.0 / (update + act),
                            "params": counts,
                        }
                    ),
                    flush=True,
                )


if __name__ == "__main__":
    main()
