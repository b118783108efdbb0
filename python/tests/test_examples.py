"""The examples as a user runs them: ``examples/cem.toml`` queued, ``polab work`` running
``examples/cem_numpy.py`` per grid point and seed on one of polab's own environments (the
polab-envs wheel), and the server's executions, series and summary table holding the runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import tomllib

import polab
from tests.conftest import Server, work_args

ROOT = Path(__file__).resolve().parents[2]


def test_the_numpy_example_runs_through_the_queue_on_a_polab_environment(server: Server, tmp_path):
    spec = tomllib.loads((ROOT / "examples" / "cem.toml").read_text())
    # The file as written, but short: one seed, a few thousand steps a job, epochs of whole
    # generations (8 or 16 episodes of 100 steps).
    spec["seeds"] = [1]
    spec["config"].update({"steps": 4800, "epoch_steps": 1600, "max_episode_steps": 100})
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(spec)
    assert experiment["jobs"]["queued"] == 4

    # The command's `python` is this interpreter: its directory first on the worker's PATH.
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    worked = subprocess.run(
        work_args(server, tmp_path / "work", "--exit-when-idle"),
        cwd=ROOT,
        env={**os.environ, "PATH": path},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert worked.returncode == 0, worked.stderr
    jobs = client.jobs(experiment["id"])
    assert [j["state"] for j in jobs] == ["succeeded"] * 4, [j["error"] for j in jobs]

    page = client.executions(experiment=experiment["id"], params={"population": 16})
    assert page["total"] == 2
    for execution in page["items"]:
        assert execution["env"] == "polab/POCanon16-v0"
        epochs = client.series(execution["id"], "test/return")
        assert epochs["idx"] == [0, 1, 2], "an epoch per 1600 steps"
        assert epochs["step"] == [1600, 3200, 4800]
        assert client.series(execution["id"], "episode/length")["value"][0] == 100.0

    table = client.table(experiment=experiment["id"], group_by=["population", "cost_limit"])
    assert len(table["rows"]) == 4, "a row per grid point"
