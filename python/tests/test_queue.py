"""A script started by a worker: ``polab.run()`` takes everything from the environment and
uploads under the job's attempt (here this test plays the worker)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

import polab
from tests.conftest import Server

SCRIPT = """
import sys, time, gymnasium, polab

defaults = {"steps": 600}
with polab.run("queued", config=defaults, epoch_steps=200) as run:
    config = run.config
    assert config == polab.config(defaults), (config, polab.config(defaults))
    env = polab.wrap(gymnasium.make("Pendulum-v1"), run)
    env.reset(seed=run.seed)
    while run.steps < config["steps"]:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            with run.testing():
                env.reset()
                for _ in range(200):
                    env.step(env.action_space.sample())
            env.reset()
            print("an epoch", flush=True)
            if config["steps"] > 10**6:  # a run to stop with SIGTERM
                time.sleep(0.2)
"""


def claim(server: Server, config: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    """Submits a job and claims it; returns the claim and the script's environment."""
    polab.Client(server.url, server.submitter).submit(
        {"name": "queued", "config": {"env": "Pendulum-v1", **config}, "seeds": [4]}
    )
    http = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.worker}"})
    claim = http.post("/api/jobs/claim", json={"worker": "test", "version": "test"}).json()["claim"]
    assert claim is not None
    return claim, {
        "POLAB_SERVER": server.url,
        "POLAB_TOKEN": server.worker,
        "POLAB_JOB_ID": str(claim["job_id"]),
        "POLAB_ATTEMPT": str(claim["attempt"]),
        "POLAB_EXECUTION_ID": str(claim["execution_id"]),
        "POLAB_CONFIG": json.dumps(claim["config"]),
        "POLAB_SEED": "4",
    }


def start(env: dict[str, str], work: Path) -> subprocess.Popen[str]:
    work.mkdir()
    return subprocess.Popen(
        [sys.executable, "-c", SCRIPT],
        env={**os.environ, **env, "POLAB_WORK_DIR": str(work)},
        stdout=subprocess.PIPE,
        text=True,
    )


def test_a_queued_script_takes_its_job_from_the_environment_and_uploads_its_epochs(
    server, tmp_path
):
    job, env = claim(server, {"steps": 1000})
    script = start(env, tmp_path / "work")
    assert script.wait(60) == 0
    client = polab.Client(server.url, server.worker)
    execution = job["execution_id"]
    series = client.series(execution, "cumulative/return")
    assert series["idx"] == [0, 1, 2, 3, 4]
    assert series["step"] == [200, 400, 600, 800, 1000]
    assert client.series(execution, "episode/length")["value"] == [200.0] * 5
    assert client.series(execution, "test/return")["idx"] == [0, 1, 2, 3, 4]
    assert len(client.series(execution, "final/test/return")["value"]) == 1
    run = tmp_path / "work" / "polab-run-1"
    assert json.loads((run / "run.json").read_text())["seed"] == 4
    assert json.loads((run / "uploaded.json").read_text()) == {
        "server": server.url,
        "execution_id": execution,
    }
    # The worker, not the script, ends the attempt.
    assert client.execution(execution)["state"] == "running"
    client.finish(job["job_id"], job["attempt"], "succeeded")
    table = client.table(id=execution)
    assert table["rows"][0]["executions"] == 1


def test_sigterm_unwinds_a_queued_script_and_flushes_what_it_holds(server, tmp_path):
    job, env = claim(server, {"steps": 10**9})
    script = start(env, tmp_path / "work")
    assert script.stdout is not None
    assert script.stdout.readline() == "an epoch\n"
    time.sleep(0.5)
    script.send_signal(signal.SIGTERM)
    assert script.wait(30) == 128 + signal.SIGTERM
    run = tmp_path / "work" / "polab-run-1"
    assert json.loads((run / "end.json").read_text()) == {"outcome": "cancelled", "error": None}
    client = polab.Client(server.url)
    held = client.series(job["execution_id"], "final/cumulative/return")
    assert len(held["value"]) == 1, "the last batch reached the server before the exit"
