"""Any Python learner through the queue: ``polab work`` runs an experiment's ``command``, and
``polab.run()`` inside it finds its job, configuration and seed with no flags."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import polab
from tests.conftest import Server, serve, work_args

TRAIN = """
import time, gymnasium, polab

config = polab.config({"steps": 400, "lr": 0.0})
if config.get("diverge"):
    raise FloatingPointError(f"the learner diverged at lr={config['lr']}")
with polab.run("queued", config=config, epoch_steps=200) as run:
    env = polab.wrap(gymnasium.make("Pendulum-v1"), run, cost=lambda o, r, te, tr, i: float(r < -8))
    env.reset(seed=run.seed)
    while run.steps < run.config["steps"]:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            with run.testing():
                env.reset()
                for _ in range(200):
                    env.step(env.action_space.sample())
            env.reset()
            time.sleep(run.config.get("pause", 0.0))
"""


def work(server: Server, directory: Path) -> subprocess.CompletedProcess[str]:
    """One worker until the queue is empty."""
    return subprocess.run(
        work_args(server, directory, "--exit-when-idle"),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_queued_command_runs_a_python_learner_per_grid_point_and_seed(server, tmp_path):
    script = tmp_path / "train.py"
    script.write_text(TRAIN)
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(
        {
            "name": "python learner",
            "tags": ["queued"],
            "command": [sys.executable, str(script)],
            "config": {"steps": 400},
            "grid": {"lr": [0.1, 0.2]},
            "seeds": [1, 2],
        }
    )
    assert experiment["jobs"]["queued"] == 4
    done = work(server, tmp_path / "work")
    assert done.returncode == 0, done.stderr
    assert client.experiment(experiment["id"])["jobs"]["succeeded"] == 4
    page = client.executions(experiment=experiment["id"], sort="id")
    assert sorted((e["params"]["lr"], e["seed"]) for e in page["items"]) == [
        (0.1, 1),
        (0.1, 2),
        (0.2, 1),
        (0.2, 2),
    ]
    for execution in page["items"]:
        assert client.series(execution["id"], "test/return")["idx"] == [0, 1]
        assert client.series(execution["id"], "episode/length")["value"] == [200.0, 200.0]
        assert len(client.series(execution["id"], "final/test/return")["value"]) == 1
    table = client.table(experiment=experiment["id"])
    assert table["group_by"] == ["lr"]
    assert [row["executions"] for row in table["rows"]] == [2, 2]
    frame = client.aggregate_frame("test/return", experiment=experiment["id"])
    assert sorted(set(frame["lr"])) == [0.1, 0.2]


def test_a_command_that_raises_fails_its_job_with_the_output_tail(server, tmp_path):
    script = tmp_path / "train.py"
    script.write_text(TRAIN)
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(
        {
            "name": "diverging learner",
            "command": [sys.executable, str(script)],
            "config": {"diverge": True, "lr": 3.0},
            "max_attempts": 1,
        }
    )
    done = work(server, tmp_path / "work")
    assert done.returncode == 0, done.stderr
    [job] = client.jobs(experiment["id"])
    assert job["state"] == "failed"
    assert job["error"] is not None
    assert "FloatingPointError: the learner diverged at lr=3.0" in job["error"]


def test_sigterm_to_the_worker_stops_the_script_which_flushes_and_the_job_is_released(
    server, tmp_path
):
    script = tmp_path / "train.py"
    script.write_text(TRAIN)
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(
        {
            "name": "endless learner",
            "command": [sys.executable, str(script)],
            "config": {"steps": 10**9},
        }
    )
    worker = subprocess.Popen(
        work_args(server, tmp_path / "work", "--exit-when-idle"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        started = time.monotonic()
        while not client.executions(experiment=experiment["id"], params={"steps": 10**9})["total"]:
            assert time.monotonic() - started < 30, "the worker never claimed the job"
            time.sleep(0.1)
        [execution] = client.executions(experiment=experiment["id"])["items"]
        while not client.series(execution["id"], "cumulative/return")["idx"]:
            assert time.monotonic() - started < 60, "the script never uploaded an epoch"
            time.sleep(0.2)
        worker.send_signal(signal.SIGTERM)
        worker.wait(60)
    finally:
        worker.kill()
    assert client.execution(execution["id"])["state"] == "released"
    assert client.jobs(experiment["id"])[0]["state"] == "queued"
    final = client.series(execution["id"], "final/cumulative/return")
    assert len(final["value"]) == 1, "the script sent what it held before it exited"
    client.cancel(experiment["id"])


def running(pid: int) -> bool:
    """Whether the process lives (a zombie, dead but not yet reaped, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def test_a_rerun_after_the_worker_was_killed_holds_each_epoch_once(tmp_path):
    script = tmp_path / "train.py"
    # The script leaves its process id where the test finds it.
    pid = (
        "import os, pathlib\n"
        "pathlib.Path(os.environ['POLAB_WORK_DIR'], 'pid').write_text(str(os.getpid()))\n"
    )
    script.write_text(pid + TRAIN)
    (tmp_path / "store").mkdir()
    servers = serve(tmp_path / "store", lease_seconds=2.0)
    server = next(servers)
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(
        {
            "name": "killed worker",
            "command": [sys.executable, str(script)],
            "config": {"steps": 4000, "pause": 0.5},
        }
    )

    def worker(name: str, *flags: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            work_args(server, tmp_path / name, "--name", name, *flags),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    first = worker("first")
    try:
        started = time.monotonic()
        while not client.executions(experiment=experiment["id"])["total"]:
            assert time.monotonic() - started < 30, "the worker never claimed the job"
            time.sleep(0.1)
        [killed] = client.executions(experiment=experiment["id"])["items"]
        while not client.series(killed["id"], "cumulative/return")["idx"]:
            assert time.monotonic() - started < 60, "the script never uploaded an epoch"
            time.sleep(0.1)
        first.kill()
        while client.jobs(experiment["id"])[0]["state"] != "queued":
            assert time.monotonic() - started < 60, "the lost lease never requeued the job"
            time.sleep(0.1)
        second = worker("second", "--exit-when-idle")
        assert second.wait(120) == 0
        page = client.executions(experiment=experiment["id"], sort="attempt")
        assert [(e["attempt"], e["state"]) for e in page["items"]] == [
            (1, "lost"),
            (2, "succeeded"),
        ]
        rerun = page["items"][1]["id"]
        assert client.series(rerun, "cumulative/return")["idx"] == list(range(20))
        assert client.series(rerun, "episode/length")["value"] == [200.0] * 20
        assert client.jobs(experiment["id"])[0]["state"] == "succeeded"
        # The first worker's script, orphaned, stopped once its attempt's uploads were refused,
        # before its end: it ended its run as stopped, not finished.
        work_dir = tmp_path / "first" / f"job-{killed['job_id']}"
        orphan = int((work_dir / "pid").read_text())
        while running(orphan):
            assert time.monotonic() - started < 120, "the orphaned script never stopped"
            time.sleep(0.1)
        end = json.loads((work_dir / "polab-run-1" / "end.json").read_text())
        assert end["outcome"] == "cancelled", end
    finally:
        first.kill()
        servers.close()
