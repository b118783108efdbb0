"""What keeping checkpoints in the artifact store costs: their size and upload time at 100 000
environment steps, and the training slowdown from uploading them.

1. Size and upload time. For each case (POCanon16 MLP, POFlowers320 attention; and POCanon16 at
   10^6 steps), a job of 100 000 (10^6) pre-training steps in one epoch runs through
   `polab serve` (SQLite, artifacts in a local directory) and one `polab work`: its checkpoint at
   that step holds a replay buffer of that many transitions and the learner's networks and
   optimizer states, as a run of as many learning steps would. The worker's `uploaded` event gives
   each artifact's size and the seconds its packing (tar and SHA-256) and its upload took.
2. Slowdown. POCanon16 MLP with a replay of 100 000 transitions learns for EPOCHS epochs of 2 000
   steps, through the worker (a checkpoint uploaded after each epoch) and through `polab train`
   (checkpoints on the local disk only), alternately, REPEATS times each. The figure is the
   learning epochs' mean `steps_per_second`; the slowdown is one minus their ratio.

Usage: python bench/artifacts.py --polab-bin target/release/polab [--repeats 2] [--epochs 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

PRETRAIN = 100_000


def config(env: str, encoder: dict[str, Any], steps: int, epoch: int, pretrain: int = PRETRAIN) -> dict[str, Any]:
    return {
        "env": env,
        "steps": steps,
        "epoch_length": epoch,
        "pretrain_steps": pretrain,
        "eval_episodes": 1,
        "final_eval_episodes": 1,
        "agent": {"encoder": encoder},
    }


MILLION = 1_000_000
# Each case: its job, and the step of the checkpoint measured (its last, its only one).
CASES = {
    "POCanon16 MLP": (config("POCanon16-v0", {"kind": "mlp"}, PRETRAIN, PRETRAIN), PRETRAIN),
    "POFlowers320 attention": (
        config("POFlowers320-v0", {"kind": "attention"}, PRETRAIN, PRETRAIN),
        PRETRAIN,
    ),
    "POCanon16 MLP, 10^6 steps": (
        config("POCanon16-v0", {"kind": "mlp"}, MILLION, MILLION, MILLION),
        MILLION,
    ),
}


class Platform:
    """`polab serve` on a fresh SQLite file with a local artifact store, and its tokens."""

    def __init__(self, polab: str, root: Path) -> None:
        self.polab = polab
        self.root = root
        db = f"sqlite://{root / 'polab.db'}"
        self.env = {**os.environ, "POLAB_DATABASE_URL": db, "RUST_LOG": "warn"}
        tokens = {
            role: self.run("token", "create", "--role", role).strip().split()[-1] for role in ("submitter", "worker")
        }
        self.worker_token = tokens["worker"]
        self.url = "http://127.0.0.1:18321"
        self.server = subprocess.Popen(
            [polab, "serve", "--bind", "127.0.0.1:18321", "--artifacts", str(root / "artifacts")],
            env=self.env,
        )
        self.http = httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {tokens['submitter']}"})
        for _ in range(100):
            try:
                self.http.get("/api/health")
                return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError("the server did not start")

    def run(self, *args: str) -> str:
        return subprocess.run([self.polab, *args], env=self.env, check=True, capture_output=True, text=True).stdout

    def train_through_worker(self, name: str, job: dict[str, Any]) -> int:
        """Submits one job, works it to the end, and answers its execution's id."""
        spec = {"name": name, "seeds": [1], "config": job}
        experiment = self.http.post("/api/experiments", json=spec).raise_for_status().json()
        subprocess.run(
            [self.polab, "work", "--server", self.url, "--exit-when-idle", "--work-dir", str(self.root / "work")],
            env={**self.env, "POLAB_TOKEN": self.worker_token},
            check=True,
        )
        page = self.http.get("/api/executions", params={"experiment": experiment["id"]}).json()
        execution: int = page["items"][0]["id"]
        return execution

    def events(self, execution: int) -> list[dict[str, Any]]:
        answer = self.http.get(f"/api/executions/{execution}/events").raise_for_status().json()
        return [e["body"] for e in answer]

    def close(self) -> None:
        self.server.terminate()
        self.server.wait()


def sizes(platform: Platform) -> None:
    print("| case | checkpoint | policy | packing (s) | checkpoint upload (s) | policy upload (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, (job, step) in CASES.items():
        execution = platform.train_through_worker(name, job)
        uploaded = [e for e in platform.events(execution) if e.get("event") == "uploaded"]
        at = next(e for e in uploaded if e["step"] == step)
        kinds = {a["kind"]: a for a in at["artifacts"]}
        mib = {k: a["bytes"] / 2**20 for k, a in kinds.items()}
        print(
            f"| {name} | {mib['checkpoint']:.1f} MiB | {mib['policy']:.2f} MiB "
            f"| {at['packing_seconds']:.2f} | {kinds['checkpoint']['seconds']:.2f} "
            f"| {kinds['policy']['seconds']:.3f} |"
        )


def learning_speed(epochs_csv: Path) -> float:
    """The mean steps per second of the epochs after pre-training, from a run's epochs.csv."""
    rows = epochs_csv.read_text().splitlines()
    header = rows[0].split(",")
    column, step = header.index("steps_per_second"), header.index("step")
    speeds = [float(r.split(",")[column]) for r in rows[1:] if int(r.split(",")[step]) > PRETRAIN]
    return statistics.mean(speeds)


def slowdown(platform: Platform, repeats: int, epochs: int) -> None:
    job = config("POCanon16-v0", {"kind": "mlp"}, PRETRAIN + 2000 * epochs, 2000)
    job["pretrain_steps"] = PRETRAIN
    toml = platform.root / "slowdown.toml"
    toml.write_text(
        "\n".join(f"{k} = {json.dumps(v)}" for k, v in job.items() if not isinstance(v, dict))
        + '\n[agent.encoder]\nkind = "mlp"\n'
    )
    worker, local = [], []
    for r in range(repeats):
        execution = platform.train_through_worker(f"slowdown {r}", job)
        series = platform.http.get(f"/api/executions/{execution}/series", params={"name": "steps_per_second"}).json()
        worker.append(statistics.mean(v for s, v in zip(series["step"], series["value"], strict=True) if s > PRETRAIN))
        out = platform.root / f"train-{r}"
        platform.run("train", "--config", str(toml), "--out", str(out))
        local.append(learning_speed(out / "epochs.csv"))
    w, t = statistics.mean(worker), statistics.mean(local)
    print(f"\nlearning steps per second, {epochs} epochs of 2000 after {PRETRAIN} pre-training")
    print(f"through the worker (uploads): {[round(x, 1) for x in worker]} mean {w:.1f}")
    print(f"polab train (local only):     {[round(x, 1) for x in local]} mean {t:.1f}")
    print(f"slowdown: {100 * (1 - w / t):+.1f}%")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--polab-bin", required=True)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--skip-sizes", action="store_true")
    parser.add_argument("--skip-slowdown", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="polab-artifacts-") as root:
        platform = Platform(args.polab_bin, Path(root))
        try:
            if not args.skip_sizes:
                sizes(platform)
            if not args.skip_slowdown:
                slowdown(platform, args.repeats, args.epochs)
        finally:
            platform.close()


if __name__ == "__main__":
    main()
