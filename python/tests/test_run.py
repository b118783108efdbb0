"""A run without a server: what it records, per episode and per epoch, into its directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium
import pytest

import polab


def batches(directory: Path) -> list[dict[str, Any]]:
    files = sorted((directory / "batches").glob("*.json"))
    assert [f.name for f in files] == [f"{n:08d}.json" for n in range(len(files))]
    return [json.loads(f.read_text()) for f in files]


def points(directory: Path) -> dict[str, list[tuple[int, int, float]]]:
    """Each series as (idx, step, value) in the order recorded."""
    series: dict[str, list[tuple[int, int, float]]] = {}
    for batch in batches(directory):
        for p in batch["points"]:
            series.setdefault(p["name"], []).append((p["idx"], p["step"], p["value"]))
    return series


def test_a_run_summarises_its_episodes_per_epoch_into_its_directory(tmp_path):
    directory = tmp_path / "run"
    with polab.run(
        "offline", config={"lr": 0.1}, tags=["t"], seed=3, epoch_steps=4, directory=directory
    ) as run:
        # Epoch 0: two training episodes of two steps, then two test episodes.
        for reward, cost in ((1.0, 0.0), (2.0, 1.0), (3.0, 0.0), (4.0, 2.0)):
            run.step(reward, cost)
            if run.steps % 2 == 0:
                run.log_episode("success", run.steps / 4)
                run.episode(reward * 2 - 1, cost, 2)
        with run.testing():
            for ret in (10.0, 20.0):
                run.step(ret, 1.0)  # test steps are not training steps
                run.episode(ret, 1.0, 1)
        # Epoch 1, cut short by the end: one step, no episode.
        run.step(5.0, 1.0)
        run.log("custom", 7.0)
        run.log("loss", 0.5, step=5)
        run.log("loss", 0.25, step=6)
    assert json.loads((directory / "run.json").read_text()) == {
        "name": "offline",
        "tags": ["t"],
        "config": {"lr": 0.1},
        "seed": 3,
    }
    assert json.loads((directory / "end.json").read_text()) == {
        "outcome": "succeeded",
        "error": None,
    }
    series = points(directory)
    assert series["episode/return"] == [(2, 2, 3.0), (4, 4, 7.0)]
    assert series["episode/cost"] == [(2, 2, 1.0), (4, 4, 2.0)]
    assert series["episode/length"] == [(2, 2, 2.0), (4, 4, 2.0)]
    assert series["episode/success"] == [(2, 2, 0.5), (4, 4, 1.0)]
    assert series["train/return"] == [(0, 4, 5.0)]
    assert series["train/cost"] == [(0, 4, 1.5)]
    assert series["train/success"] == [(0, 4, 0.75)]
    assert series["test/return"] == [(0, 4, 15.0)]
    assert series["test/return_std"] == [(0, 4, pytest.approx(50**0.5))]  # type: ignore[comparison-overlap]
    assert series["test/cost"] == [(0, 4, 1.0)]
    assert series["test/cost_std"] == [(0, 4, 0.0)]
    assert series["cumulative/return"] == [(0, 4, 10.0), (1, 5, 15.0)]
    assert series["cumulative/cost"] == [(0, 4, 3.0), (1, 5, 4.0)]
    assert [idx for idx, _, _ in series["steps_per_second"]] == [0, 1]
    assert series["custom"] == [(0, 5, 7.0)]
    assert series["loss"] == [(0, 5, 0.5), (1, 6, 0.25)]
    # The final figures: the test episodes after the last training step (none here), R, Z.
    assert "final/test/return" not in series
    assert series["final/cumulative/return"] == [(0, 5, 15.0)]
    assert series["final/cumulative/cost"] == [(0, 5, 4.0)]
    assert [idx for idx, _, _ in series["final/wall_time"]] == [0]
    events = [e for b in batches(directory) for e in b["events"]]
    assert events[0] == {"event": "started", "name": "offline", "step": 0}
    assert events[-1] == {"event": "finished", "step": 5, "outcome": "succeeded"}


def test_the_final_test_figures_are_those_after_the_last_training_step(tmp_path):
    with polab.run("final", epoch_steps=2, directory=tmp_path / "run") as run:
        run.step(1.0)
        run.step(1.0)
        with run.testing():
            run.episode(-1.0, 2.0, 1)
            run.episode(-3.0, 4.0, 1)
    series = points(tmp_path / "run")
    assert series["test/return"] == [(0, 2, -2.0)]
    assert series["final/test/return"] == [(0, 2, -2.0)]
    assert series["final/test/cost"] == [(0, 2, 3.0)]
    assert series["final/test/return_std"] == [(0, 2, pytest.approx(2**0.5))]  # type: ignore[comparison-overlap]


def test_a_block_that_raises_ends_the_run_failed_with_its_message(tmp_path):
    def train() -> None:
        with polab.run("boom", directory=tmp_path / "run") as run:
            run.step(1.0)
            raise RuntimeError("the learner diverged")

    with pytest.raises(RuntimeError):
        train()
    end = json.loads((tmp_path / "run" / "end.json").read_text())
    assert end == {"outcome": "failed", "error": "RuntimeError: the learner diverged"}


def test_values_that_cannot_be_stored_are_refused_where_they_are_logged(tmp_path):
    run = polab.run("nan", directory=tmp_path / "run")
    with pytest.raises(ValueError, match="not a finite number"):
        run.log("loss", float("nan"))
    run.log("once", 1.0)
    with pytest.raises(ValueError, match="logged once per run"):
        run.log("once", 2.0)
    with pytest.raises(ValueError, match="the wrapper's own"):
        run.log_episode("return", 2.0)
    run.close()
    run.close()
    assert json.loads((tmp_path / "run" / "end.json").read_text())["outcome"] == "succeeded"


def test_a_directory_that_holds_a_run_is_not_written_over(tmp_path):
    polab.run("first", directory=tmp_path / "run").close()
    with pytest.raises(FileExistsError):
        polab.run("second", directory=tmp_path / "run")


def test_the_wrapper_records_a_gymnasium_environment_with_a_cost_function(tmp_path):
    def cost(obs, reward, terminated, truncated, info) -> float:
        return 1.0 if abs(obs[0]) > 0.1 else 0.0

    with polab.run("cartpole", epoch_steps=200, directory=tmp_path / "run") as run:
        env = polab.wrap(gymnasium.make("CartPole-v1"), run, cost=cost)
        env.reset(seed=0)
        for _ in range(400):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        with run.testing():
            env.reset(seed=1)
            done = False
            while not done:
                _, _, terminated, truncated, _ = env.step(0)
                done = terminated or truncated
    series = points(tmp_path / "run")
    lengths = [v for _, _, v in series["episode/length"]]
    returns = [v for _, _, v in series["episode/return"]]
    assert lengths == returns, "CartPole pays 1 a step"
    assert [step for _, step, _ in series["episode/length"]] == [
        int(sum(lengths[: i + 1])) for i in range(len(lengths))
    ]
    assert all(0 <= c <= n for (_, _, c), n in zip(series["episode/cost"], lengths, strict=True))
    assert [(idx, step) for idx, step, _ in series["cumulative/return"]] == [(0, 200), (1, 400)]
    assert series["cumulative/return"][-1][2] == 400.0
    assert len(series["final/test/return"]) == 1
    assert series["test/return"][0][0] == 1


def test_info_cost_is_the_default_as_safety_gymnasium_reports_it(tmp_path):
    class Costly(gymnasium.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated, truncated, {**info, "cost": 0.5}

    with polab.run("costly", epoch_steps=10, directory=tmp_path / "run") as run:
        env = polab.wrap(Costly(gymnasium.make("Pendulum-v1", max_episode_steps=10)), run)
        env.reset(seed=0)
        for _ in range(10):
            env.step(env.action_space.sample())
    series = points(tmp_path / "run")
    assert series["episode/cost"] == [(10, 10, 5.0)]
    assert series["cumulative/cost"] == [(0, 10, 5.0)]


def test_config_merges_the_queued_jobs_configuration_into_the_defaults(monkeypatch):
    monkeypatch.delenv("POLAB_JOB_ID", raising=False)
    assert polab.config({"lr": 1, "net": {"hidden": 64}}) == {"lr": 1, "net": {"hidden": 64}}
    monkeypatch.setenv("POLAB_JOB_ID", "1")
    monkeypatch.setenv("POLAB_CONFIG", '{"net": {"layers": 3}, "seed": 2}')
    assert polab.config({"lr": 1, "net": {"hidden": 64}}) == {
        "lr": 1,
        "net": {"hidden": 64, "layers": 3},
        "seed": 2,
    }
    monkeypatch.setenv("POLAB_CONFIG", "[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        polab.config()


def test_a_closed_run_records_nothing_more(tmp_path):
    run = polab.run("closed", directory=tmp_path / "run")
    run.close()
    with pytest.raises(RuntimeError, match="is closed"):
        run.step(1.0)


def test_the_run_works_without_gymnasium(tmp_path):
    script = f"""
import sys
sys.modules["gymnasium"] = None
import polab
with polab.run("bare", directory={str(tmp_path / "run")!r}) as run:
    run.step(1.0)
try:
    polab.wrap(object(), run)
except ImportError as e:
    print(e)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "polab.wrap needs Gymnasium: pip install 'polab[gymnasium]'",
    ]
