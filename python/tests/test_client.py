"""The client against a real server: submit, list, filter, read and render."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pandas as pd
import pytest

import polab
from tests.conftest import Server, free_port

REPO = Path(__file__).resolve().parents[2]
SPEC: dict[str, Any] = {
    "name": "client test",
    "tags": ["client"],
    "config": {"env": "Pendulum-v1", "steps": 2000, "epoch_length": 1000},
    "grid": {"agent.cost_limit": ["none", 20.0]},
    "seeds": [1, 2],
}


def record(server: Server) -> list[int]:
    """Works the queue as a worker would: each job gets two epochs, its final test return
    and an event. Returns the execution ids."""
    worker = polab.Client(server.url, server.worker)
    http = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.worker}"})
    ids = []
    while True:
        body = {"worker": "test", "version": "test"}
        claim = http.post("/api/jobs/claim", json=body).json()["claim"]
        if claim is None:
            break
        job, attempt = claim["job_id"], claim["attempt"]
        limit = claim["config"]["agent"]["cost_limit"]
        seed = claim["config"]["seed"]
        base = -100.0 * seed - (0 if limit is None else 50)
        points: list[polab.types.Point] = []
        for epoch in range(2):
            step = 1000 * (epoch + 1)
            for name, value in (("test/return", base + epoch), ("test/cost", 10.0 + epoch)):
                points.append(
                    {"name": name, "idx": epoch, "step": step, "wall_time": 1.0, "value": value}
                )
        points.append(
            {
                "name": "final/test/return",
                "idx": 0,
                "step": 2000,
                "wall_time": 2.0,
                "value": base + 2,
            }
        )
        assert worker.upload(job, attempt, 0, points, [{"event": "started"}])
        assert not worker.upload(job, attempt, 0, points), "a resent batch is stored once"
        ids.append(claim["execution_id"])
        worker.finish(job, attempt, "succeeded")
    return ids


@pytest.fixture(scope="module")
def seeded(server: Server) -> dict[str, Any]:
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(SPEC)
    ids = record(server)
    return {"experiment": experiment, "executions": ids}


def test_a_submitted_experiment_expands_its_grid_and_seeds_into_jobs(server, seeded):
    client = polab.Client(server.url)
    experiment = client.experiment(seeded["experiment"]["id"])
    assert experiment["name"] == "client test"
    assert experiment["jobs"]["succeeded"] == 4
    assert [e["id"] for e in client.experiments()] == [experiment["id"]]
    jobs = client.jobs(experiment["id"])
    assert sorted(j["seed"] for j in jobs) == [1, 1, 2, 2]


def test_a_toml_file_submits_as_polab_submit_takes_it_and_cancels(server, seeded):
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(REPO / "experiments/platform/canon-encoders.toml")
    assert experiment["jobs"]["queued"] == 24
    assert experiment["spec"]["grid"]["agent.encoder.kind"] == ["mlp", "lstm", "gru", "attention"]
    cancelled = client.cancel(experiment["id"])
    assert cancelled["jobs"]["cancelled"] == 24


def test_every_filter_of_the_executions_list_reaches_the_server(server, seeded):
    client = polab.Client(server.url)
    experiment = seeded["experiment"]["id"]
    page = client.executions(experiment=experiment)
    assert page["total"] == 4
    assert [e["id"] for e in page["items"]] == sorted(seeded["executions"], reverse=True)
    first = seeded["executions"][0]
    assert [e["id"] for e in client.executions(id=first)["items"]] == [first]
    assert client.executions(env="Pendulum-v1", experiment=experiment)["total"] == 4
    assert client.executions(env="POCanon16-v0")["total"] == 0
    assert client.executions(encoder="mlp", experiment=experiment)["total"] == 4
    assert client.executions(state="succeeded", tag="client")["total"] == 4
    assert client.executions(state="failed")["total"] == 0
    assert client.executions(tag="nothing")["total"] == 0
    constrained = client.executions(params={"agent.cost_limit": 20})
    assert constrained["total"] == 2
    assert {e["params"]["agent.cost_limit"] for e in constrained["items"]} == {20.0}
    both = client.executions(params={"agent.cost_limit": 20, "seed": 2})
    assert [e["seed"] for e in both["items"]] == [2]
    by_seed = client.executions(sort="seed", limit=2, offset=1, experiment=experiment)
    assert by_seed["total"] == 4
    assert [e["seed"] for e in by_seed["items"]] == [1, 2]


def test_a_filter_the_server_refuses_raises_with_its_message(server, seeded):
    client = polab.Client(server.url)
    with pytest.raises(polab.BadRequest) as refused:
        client.executions(sort="colour")
    assert refused.value.status == 422
    assert "cannot sort by `colour`" in refused.value.message
    with pytest.raises(polab.BadRequest, match="`limit` may be at most 1000"):
        client.executions(limit=5000)


def test_executions_filter_sort_and_carry_figures_of_their_results(server, seeded):
    client = polab.Client(server.url)
    experiment = seeded["experiment"]["id"]
    # Final test return: -100 seed, less 50 under the cost limit of 20.
    best = client.executions(
        experiment=experiment,
        sort="-metric.final/test/return",
        columns=["final/test/return", "max(test/cost)", "mean(test/return,1)"],
    )
    figures = [e["metrics"]["final/test/return"] for e in best["items"]]
    assert figures == [-98.0, -148.0, -198.0, -248.0]
    assert {e["metrics"]["max(test/cost)"] for e in best["items"]} == {11.0}
    assert [e["metrics"]["mean(test/return,1)"] for e in best["items"]] == [-99, -149, -199, -249]
    kept = client.executions(
        experiment=experiment, where=["final/test/return>=-148", "test/cost=11"]
    )
    assert kept["total"] == 2
    assert client.executions(experiment=experiment, where=["final/test/return<-300"])["total"] == 0
    frame = client.executions_frame(
        experiment=experiment, sort="metric.final/test/return", columns=["final/test/return"]
    )
    assert frame["final/test/return"].tolist() == [-248.0, -198.0, -148.0, -98.0]
    with pytest.raises(polab.BadRequest, match="`lots` is not a finite number"):
        client.executions(where=["final/test/return>lots"])


def test_errors_carry_the_status_and_the_servers_message(server, seeded):
    with pytest.raises(polab.NotFound) as missing:
        polab.Client(server.url).execution(999999)
    assert missing.value.status == 404
    assert missing.value.message
    with pytest.raises(polab.Unauthorized, match="needs an API token of role submitter"):
        polab.Client(server.url).submit(SPEC)
    with pytest.raises(polab.Forbidden, match="a worker token may not do this"):
        polab.Client(server.url, server.worker).submit(SPEC)
    with pytest.raises(polab.Unauthorized, match="unknown API token"):
        polab.Client(server.url, "polab_nonsense").experiments()
    with pytest.raises(polab.BadRequest) as invalid:
        polab.Client(server.url, server.submitter).submit({"name": "x", "colour": "red"})
    assert "colour" in invalid.value.message
    with pytest.raises(polab.Unreachable):
        polab.Client(f"http://127.0.0.1:{free_port()}").experiments()
    assert isinstance(invalid.value, polab.PolabError)


def test_series_and_events_read_back_what_was_uploaded(server, seeded):
    client = polab.Client(server.url)
    execution = seeded["executions"][0]
    detail = client.execution(execution)
    assert {"name": "test/return", "points": 2} in detail["series"]
    assert detail["config"]["env"] == "Pendulum-v1"
    series = client.series(execution, "test/return")
    assert series["idx"] == [0, 1]
    assert series["step"] == [1000, 2000]
    assert client.events(execution) == [{"seq": 0, "body": {"event": "started"}}]
    frame = client.series_frame(execution, "test/return")
    assert list(frame.columns) == ["idx", "step", "wall_time", "value"]
    assert frame["value"].tolist() == series["value"]


def test_aggregates_group_by_setting_and_collapse_the_seeds(server, seeded):
    client = polab.Client(server.url)
    experiment = seeded["experiment"]["id"]
    groups = client.aggregate("test/return", experiment=experiment)
    assert sorted(g["key"]["agent.cost_limit"] is None for g in groups) == [False, True]
    for group in groups:
        assert group["executions"] == 2
        assert group["x"] == [1000.0, 2000.0]
        assert group["std"][0] == pytest.approx(math.sqrt(5000))
    one = client.aggregate("test/return", group_by=[], x="index", experiment=experiment)
    assert len(one) == 1
    assert one[0]["x"] == [0.0, 1.0]
    assert one[0]["count"] == [4, 4]
    frame = client.aggregate_frame("test/return", experiment=experiment)
    assert len(frame) == 4
    assert {"agent.cost_limit", "executions", "x", "mean", "std", "count"} <= set(frame.columns)
    assert client.aggregate("test/return", params={"agent.cost_limit": 20})[0]["executions"] == 2


def test_the_summary_table_comes_as_json_latex_csv_and_a_frame(server, seeded):
    client = polab.Client(server.url)
    experiment = seeded["experiment"]["id"]
    table = client.table(experiment=experiment, baseline={"agent.cost_limit": None})
    assert table["group_by"] == ["agent.cost_limit"]
    assert [row["baseline"] for row in table["rows"]].count(True) == 1
    test_return = [c["key"] for c in table["columns"]].index("test/return")
    means = sorted(row["cells"][test_return]["mean"] or 0.0 for row in table["rows"])
    # The final test return of the seeds 1 and 2: -98 and -198 unconstrained, 50 less at d=20.
    assert means == pytest.approx([-198.0, -148.0])
    latex = client.table_text("tex", experiment=experiment)
    assert "\\toprule" in latex
    assert "agent.cost\\_limit=20 & $-198 \\pm 71$" in latex
    csv = client.table_text("csv", experiment=experiment)
    assert csv.startswith("group,executions,baseline,test/return mean")
    frame = client.table_frame(experiment=experiment)
    assert isinstance(frame, pd.DataFrame)
    assert sorted(frame["test/return"]) == pytest.approx([-198.0, -148.0])
    assert set(frame["test/return_n"]) == {2}


def test_charts_come_as_svg_pgfplots_and_csv(server, seeded):
    client = polab.Client(server.url)
    experiment = seeded["experiment"]["id"]
    svg = client.chart("test/return", experiment=experiment, title="Returns", smooth=0.5)
    assert svg.startswith(b"<svg")
    assert b"Returns" in svg
    tex = client.chart("test/cost", format="tex", band="minmax", log_y=True, experiment=experiment)
    assert b"\\usepackage{pgfplots}" in tex
    assert b"\\begin{axis}" in tex
    csv = client.chart("test/return", format="csv", group_by=[], experiment=experiment)
    assert csv.decode().splitlines()[1].startswith("all,1000,-175,")
    with pytest.raises(polab.NotFound, match="no point of `nothing`"):
        client.chart("nothing", experiment=experiment)


def test_metric_names_and_the_vocabulary(server, seeded):
    client = polab.Client(server.url)
    names = client.metrics(experiment=seeded["experiment"]["id"])
    assert names == sorted(["final/test/return", "test/cost", "test/return"])
    vocabulary = client.vocabulary()
    assert "test/return" in [m["name"] for m in vocabulary["metrics"]]
    assert "succeeded" in vocabulary["execution_states"]
    assert client.health()["status"] == "ok"


def test_the_executions_frame_has_a_row_per_execution(server, seeded):
    client = polab.Client(server.url)
    frame = client.executions_frame(experiment=seeded["experiment"]["id"], sort="id")
    assert frame["id"].tolist() == sorted(seeded["executions"])
    assert set(frame["state"]) == {"succeeded"}


def test_the_client_reads_without_pandas_and_says_what_frames_need(server, seeded):
    script = f"""
import sys
sys.modules["pandas"] = None
import polab
client = polab.Client({server.url!r})
print(client.executions(experiment={seeded["experiment"]["id"]})["total"])
try:
    client.series_frame({seeded["executions"][0]}, "test/return")
except ImportError as e:
    print(e)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["4", "DataFrames need pandas: pip install 'polab[pandas]'"]
