"""The results service at fleet scale: the same questions about thousands of runs put to polab,
FastTrackML and MLflow 3, each holding the same data on a fresh SQLite file on this machine.

The data: RUNS runs in one experiment, group g = 0..9 (the setting `p00`) times seed s = 0..RUNS/10-1,
each with 19 more settings p01..p19 (one value each), a series `episode_return` of POINTS points
(step i: g*10 + s*0.01 + sin(i/50)), and two final figures, `final_test_return` = g*10 + s*0.01
(so the best runs are known: group 9, the largest seeds) and `final_test_cost` = (7s) % 50. polab
names them `episode/return`, `final/test/return` and `final/test/cost`; it gets its runs as the
jobs of one `command` experiment (grid p00 x seeds), claimed, fed one batch and finished over its
REST API; MLflow and FastTrackML get theirs through MlflowClient (`create_run`, `log_batch`,
`set_terminated`), four runs at a time everywhere. Loading is timed and printed, but it is not the
point: at 1000 runs of 1000 points MLflow takes some 5 minutes of the whole run's 10 (2 cores).
For larger runs, --mlflow-points gives MLflow's runs only the first MLFLOW_POINTS points of the
series: the searches read only the final figures, and query 5b checks whatever series it holds.

Each query is the median (and the fastest) of 5 timed calls over HTTP after an untimed one, in
ms, each answer checked against the known order (a wrong answer stops the benchmark):

1. the 50 best runs by final test return in group 3 (`param.p00=3` / `params.p00 = '3'`);
2. the 50 best runs overall;
3. the 50 best runs whose final test cost exceeds 40;
4. page 2 of query 2 (polab: offset=50; MLflow: the first page's page_token, only the second call
   timed);
5. the aggregated chart of the episode return: polab's `/api/aggregate` (500 buckets) over every
   group (5a) and over group 3 (5b) and its summary `/api/table` by group (5c), computed in its
   store. MLflow and FastTrackML aggregate nothing, so 5b times what their user does instead: a
   search for the 100 runs of group 3, then their series in the fewest requests the server
   offers (MLflow: get-history-bulk-interval, 500 steps a run; FastTrackML: its get-histories,
   every point as Arrow, the request of fasttrackml's FasttrackmlClient.get_metric_histories,
   which does not import beside MLflow 3; else get_metric_history run by run). A call that takes
   over 10 s is timed once.

FastTrackML 0.6.0 cuts the last base64 group off the page token of offset 50 (`{"offset":50`)
and then refuses it: query 4 passes it the token it meant, and the table marks that with `*`.

Usage, from a virtualenv with mlflow (and its pyarrow), httpx, fasttrackml's `fml` binary and
polab's package (pip install ./python: bench/python_ingest.py, whose helpers this uses, imports it):

    python bench/results_trackers.py --polab-bin target/release/polab [--runs 1000] [--points 1000]
        [--mlflow-points 1000] [--trackers polab,fasttrackml,mlflow]
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import mlflow
from mlflow.entities import Metric, Param
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient
from mlflow_ingest import free_port, mlflow_server
from python_ingest import server, wait_for

GROUPS = 10
GROUP = 3  # the group of queries 1 and 5b
PAGE = 50
COST_ABOVE = 40
BUCKETS = 500
REPEATS = 5
ONCE_OVER_S = 10.0
LOAD_THREADS = 4
POLAB_BATCH = 10_000
MLFLOW_BATCH = 1000  # MLflow's most entities (metrics + params) in one log_batch
TRACKERS = ("polab", "fasttrackml", "mlflow")
TITLES = {"polab": "polab", "fasttrackml": "FastTrackML", "mlflow": "MLflow"}
# p01..p19: one value each, numbers and strings.
FIXED: dict[str, float | str] = {f"p{i:02d}": i / 1000 if i % 2 else f"v{i}" for i in range(1, 20)}

Q1 = f"1. top {PAGE} by final test return, group {GROUP}"
Q2 = f"2. top {PAGE} by final test return, all runs"
Q3 = f"3. final test cost > {COST_ABOVE}, top {PAGE} by return"
Q4 = f"4. page 2 of query 2 (runs {PAGE + 1}-{2 * PAGE})"
Q5A = f"5a. episode return by group, every group, {BUCKETS} buckets"
Q5B = f"5b. episode return of group {GROUP}'s runs (polab: aggregated, {BUCKETS} buckets)"
Q5C = "5c. summary table by group"
ROWS = (Q1, Q2, Q3, Q4, Q5A, Q5B, Q5C)

Run = tuple[int, int]  # (group, seed)


def final_return(run: Run) -> float:
    return run[0] * 10 + run[1] * 0.01


def final_cost(run: Run) -> float:
    return float(run[1] * 7 % 50)


def series_value(run: Run, i: int) -> float:
    return final_return(run) + math.sin(i / 50)


@dataclass
class Cell:
    """A query's times in ms, or why it has none."""

    times: list[float] | None = None
    note: str = "—"
    mark: str = ""

    def __str__(self) -> str:
        if not self.times:
            return self.note
        if len(self.times) == 1:
            return f"{self.times[0]:.0f}, once{self.mark}"
        return f"{statistics.median(self.times):.1f} ({min(self.times):.1f}){self.mark}"


@dataclass
class Data:
    runs: list[Run]
    points: int

    def best(self, keep: Callable[[Run], bool] = lambda _: True, offset: int = 0) -> list[Run]:
        return sorted(filter(keep, self.runs), key=final_return, reverse=True)[offset : offset + PAGE]

    @property
    def expected(self) -> dict[str, list[Run]]:
        return {
            Q1: self.best(lambda r: r[0] == GROUP),
            Q2: self.best(),
            Q3: self.best(lambda r: final_cost(r) > COST_ABOVE),
            Q4: self.best(offset=PAGE),
        }


def timed(call: Callable[[], Any], check: Callable[[Any], None]) -> Cell:
    """Times `call` REPEATS times after an untimed first call (the only one when it takes over
    ONCE_OVER_S), checking every answer."""
    times = []
    for n in range(REPEATS + 1):
        started = time.perf_counter()
        answer = call()
        seconds = time.perf_counter() - started
        check(answer)
        if n == 0 and seconds > ONCE_OVER_S:
            return Cell([seconds * 1e3])
        if n > 0:
            times.append(seconds * 1e3)
    return Cell(times)


def same(tracker: str, query: str, got: list[Run], want: list[Run]) -> None:
    if got != want:
        raise SystemExit(f"{tracker} answered query {query!r} wrongly:\n  got  {got[:8]}...\n  want {want[:8]}...")


def loaded(tracker: str, seconds: float, data: Data, points: int) -> None:
    total = len(data.runs) * (points + 2)
    print(f"{tracker}: {len(data.runs)} runs, {total} points loaded in {seconds:.1f} s", file=sys.stderr)


# polab


def polab_call(client: httpx.Client, method: str, path: str, **kwargs: Any) -> Any:
    response = client.request(method, path, **kwargs)
    if response.is_error:
        raise SystemExit(f"polab {method} {path}: {response.status_code} {response.text}")
    return response.json()


def polab_load(client: httpx.Client, data: Data) -> None:
    spec = {
        "name": "trackers",
        "command": ["true"],
        "config": {"env": "POCanon16-v0", **FIXED},
        "grid": {"p00": list(range(GROUPS))},
        "seeds": sorted({seed for _, seed in data.runs}),
    }
    polab_call(client, "POST", "/api/experiments", json=spec)

    def work(worker: int) -> None:
        while True:
            body = {"worker": f"bench-{worker}", "version": "", "commands": True}
            claim = polab_call(client, "POST", "/api/jobs/claim", json=body)["claim"]
            if claim is None:
                return
            run = (int(claim["config"]["p00"]), int(claim["config"]["seed"]))
            points = [{"name": "final/test/return", "idx": 0, "step": 0, "wall_time": 0.0, "value": final_return(run)}]
            points.append({"name": "final/test/cost", "idx": 0, "step": 0, "wall_time": 0.0, "value": final_cost(run)})
            points += [
                {"name": "episode/return", "idx": i, "step": i, "wall_time": i * 0.001, "value": series_value(run, i)}
                for i in range(data.points)
            ]
            job, attempt = claim["job_id"], claim["attempt"]
            for seq, start in enumerate(range(0, len(points), POLAB_BATCH)):
                batch = {"attempt": attempt, "seq": seq, "points": points[start : start + POLAB_BATCH], "events": []}
                polab_call(client, "POST", f"/api/jobs/{job}/batches", json=batch)
            polab_call(client, "POST", f"/api/jobs/{job}/finish", json={"attempt": attempt, "outcome": "succeeded"})

    with ThreadPoolExecutor(LOAD_THREADS) as pool:
        list(pool.map(work, range(LOAD_THREADS)))
    held = polab_call(client, "GET", "/api/executions", params={"state": "succeeded", "limit": 1})["total"]
    assert held == len(data.runs), held


def polab_queries(client: httpx.Client, data: Data) -> dict[str, Cell]:
    sort = [("sort", "-metric.final/test/return"), ("limit", str(PAGE))]
    columns = [("column", "final/test/return"), ("column", "final/test/cost")]
    queries = {
        Q1: [("param.p00", str(GROUP)), *sort, *columns],
        Q2: [*sort, *columns],
        Q3: [(f"metric.final/test/cost>{COST_ABOVE}", ""), *sort, *columns],
        Q4: [*sort, ("offset", str(PAGE)), *columns],
    }
    cells = {}
    for query, params in queries.items():
        want = data.expected[query]

        def check(page: dict[str, Any], query: str = query, want: list[Run] = want) -> None:
            items = page["items"]
            same("polab", query, [(int(e["params"]["p00"]), int(e["seed"])) for e in items], want)
            for e, run in zip(items, want, strict=True):
                figures = (e["metrics"]["final/test/return"], e["metrics"]["final/test/cost"])
                assert figures == (final_return(run), final_cost(run)), (query, e)

        cells[query] = timed(lambda p=params: polab_call(client, "GET", "/api/executions", params=p), check)

    def chart(groups: list[int]) -> Callable[[list[dict[str, Any]]], None]:
        def check(series: list[dict[str, Any]]) -> None:
            assert sorted(int(s["key"]["p00"]) for s in series) == groups, [s["key"] for s in series]
            for s in series:
                g = int(s["key"]["p00"])
                seeds = [seed for group, seed in data.runs if group == g]
                assert s["executions"] == len(seeds), s["executions"]
                assert 0 < len(s["x"]) <= BUCKETS, len(s["x"])
                centre = g * 10 + statistics.mean(seeds) * 0.01
                assert all(abs(m - centre) <= 1.0 + 1e-9 for m in s["mean"]), (g, s["mean"][:3])

        return check

    aggregate = [("metric", "episode/return"), ("group_by", "p00"), ("buckets", str(BUCKETS))]
    cells[Q5A] = timed(
        lambda: polab_call(client, "GET", "/api/aggregate", params=aggregate), chart(list(range(GROUPS)))
    )
    group = [*aggregate, ("param.p00", str(GROUP))]
    cells[Q5B] = timed(lambda: polab_call(client, "GET", "/api/aggregate", params=group), chart([GROUP]))
    table = client.get("/api/table", params={"group_by": "p00"})
    if table.is_error:
        print(f"polab /api/table: {table.status_code} {table.text}", file=sys.stderr)
        cells[Q5C] = Cell(note=f"error {table.status_code}")
    else:

        def check_table(answer: dict[str, Any]) -> None:
            assert len(answer["rows"]) == GROUPS, answer["rows"][:2]

        cells[Q5C] = timed(lambda: polab_call(client, "GET", "/api/table", params={"group_by": "p00"}), check_table)
    return cells


def polab_tracker(binary: str, work: Path, data: Data) -> tuple[float, dict[str, Cell]]:
    db = f"sqlite://{work}/polab.db"
    create = [binary, "token", "create", "--database-url", db, "--role", "admin", "--name", "bench"]
    token = subprocess.run(create, check=True, capture_output=True, text=True).stdout.strip()
    port = free_port()
    with (
        server([binary, "serve", "--database-url", db, "--bind", f"127.0.0.1:{port}"], {"RUST_LOG": "warn"}),
        httpx.Client(
            base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}, timeout=600
        ) as client,
    ):
        wait_for(lambda: client.get("/api/health").raise_for_status(), "polab serve")
        started = time.perf_counter()
        polab_load(client, data)
        seconds = time.perf_counter() - started
        loaded("polab", seconds, data, data.points)
        return seconds, polab_queries(client, data)


# MLflow and FastTrackML


def fml_binary() -> str:
    return shutil.which("fml") or str(Path(sys.executable).parent / "fml")


def fml_server(work: Path, port: int) -> list[str]:
    """The command line of a FastTrackML server on a fresh SQLite store in ``work``."""
    return [fml_binary(), "server", "--listen-address", f"127.0.0.1:{port}", "--database-uri", f"sqlite://{work}/fml.db",
            "--default-artifact-root", f"{work}/fml-artifacts"]  # fmt: skip


def mlflow_load(client: MlflowClient, experiment: str, data: Data, points: int) -> None:
    stamp = int(time.time() * 1000)

    def log(run: Run) -> None:
        run_id = client.create_run(experiment, run_name=f"g{run[0]}-s{run[1]}").info.run_id
        settings = {"p00": run[0], "seed": run[1], **FIXED}
        params = [Param(k, str(v)) for k, v in settings.items()]
        metrics = [
            Metric("final_test_return", final_return(run), stamp, 0),
            Metric("final_test_cost", final_cost(run), stamp, 0),
            *(Metric("episode_return", series_value(run, i), stamp + i, i) for i in range(points)),
        ]
        first = MLFLOW_BATCH - len(params)
        client.log_batch(run_id, metrics=metrics[:first], params=params)
        for start in range(first, len(metrics), MLFLOW_BATCH):
            client.log_batch(run_id, metrics=metrics[start : start + MLFLOW_BATCH])
        client.set_terminated(run_id)

    with ThreadPoolExecutor(LOAD_THREADS) as pool:
        list(pool.map(log, data.runs))


History = list[tuple[str, int, float]]  # (run id, step, value)


def history_fetch(
    tracker: str, url: str, client: MlflowClient, experiment: str
) -> tuple[Callable[[], Any], Callable[[Any], History], str]:
    """What a user of this tracker does for group GROUP's chart: find its runs, fetch their series
    in the fewest requests the server offers; how to read the answer, and what it does."""

    def run_ids() -> list[str]:
        runs = client.search_runs([experiment], filter_string=f"params.p00 = '{GROUP}'", max_results=1000)
        return [r.info.run_id for r in runs]

    session = httpx.Client(base_url=url, timeout=600)
    if tracker == "fasttrackml":
        # FastTrackML's Python client (fasttrackml.FasttrackmlClient.get_metric_histories) does
        # not import beside MLflow 3: its request, read the same way (an Arrow stream).
        import pyarrow

        def histories() -> Any:
            query = {"run_ids": run_ids(), "metric_keys": ["episode_return"], "run_view_type": "ACTIVE_ONLY"}
            response = session.post("/api/2.0/mlflow/metrics/get-histories", json={**query, "max_results": 10**7})
            response.raise_for_status()
            with pyarrow.ipc.open_stream(response.content) as reader:
                return reader.read_all()

        def table(answer: Any) -> History:
            columns = answer.to_pydict()
            return list(zip(columns["run_id"], columns["step"], columns["value"], strict=True))

        return histories, table, "the runs' search, then get-histories (FastTrackML's own: every point, as Arrow)"

    path = "/ajax-api/2.0/mlflow/metrics/get-history-bulk-interval"
    if session.get(path, params={"run_ids": run_ids()[:1], "metric_key": "episode_return"}).status_code == 200:

        def bulk() -> Any:
            query = {"run_ids": run_ids(), "metric_key": "episode_return", "max_results": BUCKETS}
            response = session.get(path, params=query)
            response.raise_for_status()
            return response.json()["metrics"]

        def points(answer: Any) -> History:
            return [(m["run_id"], int(m["step"]), m["value"]) for m in answer]

        return bulk, points, f"the runs' search, then get-history-bulk-interval ({BUCKETS} steps a run at most)"

    def each() -> Any:
        return [(run_id, client.get_metric_history(run_id, "episode_return")) for run_id in run_ids()]

    def metrics(answer: Any) -> History:
        return [(run_id, m.step, m.value) for run_id, history in answer for m in history]

    return each, metrics, "the runs' search, then get_metric_history run by run"


def mlflow_queries(
    tracker: str, url: str, client: MlflowClient, experiment: str, data: Data, points: int
) -> tuple[dict[str, Cell], list[str]]:
    name = TITLES[tracker]
    order = ["metrics.final_test_return DESC"]
    filters = {Q1: f"params.p00 = '{GROUP}'", Q2: "", Q3: f"metrics.final_test_cost > {COST_ABOVE}"}
    first = client.search_runs([experiment], order_by=order, max_results=PAGE)
    calls: dict[str, Callable[[], Any]] = {
        q: lambda f=f: client.search_runs([experiment], filter_string=f, order_by=order, max_results=PAGE)
        for q, f in filters.items()
    }
    notes = []
    token = first.token
    if token:
        try:
            client.search_runs([experiment], order_by=order, max_results=PAGE, page_token=token)
        except MlflowException as error:
            # FastTrackML 0.6.0 cuts the last base64 group off its tokens ({"offset":50} comes
            # back as eyJvZmZzZXQiOjUw): the token it meant, where that is what it cut.
            meant = base64.b64encode(json.dumps({"offset": PAGE}, separators=(",", ":")).encode()).decode()
            if not meant.startswith(token):
                raise
            notes.append(f"{name} 4: its page token {token!r} is refused ({error.message}); timed with {meant!r}.")
            token = meant
        calls[Q4] = lambda: client.search_runs([experiment], order_by=order, max_results=PAGE, page_token=token)
    else:  # one page holds every run
        calls[Q4] = list
    cells = {}
    for query, call in calls.items():
        want = data.expected[query]

        def check(runs: Any, query: str = query, want: list[Run] = want) -> None:
            got = [(int(r.data.params["p00"]), int(r.data.params["seed"])) for r in runs]
            same(name, query, got, want)
            for r, run in zip(runs, want, strict=True):
                figures = (r.data.metrics["final_test_return"], r.data.metrics["final_test_cost"])
                assert figures == (final_return(run), final_cost(run)), (query, r.data.metrics)

        cells[query] = timed(call, check)

    fetch, read, how = history_fetch(tracker, url, client, experiment)
    group = client.search_runs([experiment], filter_string=f"params.p00 = '{GROUP}'", max_results=1000)
    run_of = {r.info.run_id: (int(r.data.params["p00"]), int(r.data.params["seed"])) for r in group}
    assert sorted(run_of.values()) == sorted(r for r in data.runs if r[0] == GROUP)

    def check_history(answer: Any) -> None:
        held: dict[str, int] = {}
        for run_id, step, value in read(answer):
            assert 0 <= step < points and value == series_value(run_of[run_id], step), (run_id, step, value)
            held[run_id] = held.get(run_id, 0) + 1
        assert held.keys() == run_of.keys(), len(held)
        assert all(min(points, BUCKETS) <= n <= points for n in held.values()), sorted(set(held.values()))

    cells[Q5B] = timed(fetch, check_history)
    if token != first.token:
        cells[Q4].mark = "*"
    return cells, [f"{name} 5b: {how}.", *notes]


def mlflow_tracker(
    tracker: str, command: list[str], port: int, data: Data, points: int
) -> tuple[float, dict[str, Cell], list[str]]:
    name = TITLES[tracker]
    url = f"http://127.0.0.1:{port}"
    with server(command):
        wait_for(lambda: httpx.get(f"{url}/health").raise_for_status(), name)
        client = MlflowClient(tracking_uri=url)
        experiment = client.create_experiment("trackers")
        started = time.perf_counter()
        mlflow_load(client, experiment, data, points)
        seconds = time.perf_counter() - started
        loaded(name, seconds, data, points)
        cells, notes = mlflow_queries(tracker, url, client, experiment, data, points)
        return seconds, cells, notes


def version(command: list[str]) -> str:
    return subprocess.run(command, capture_output=True, text=True).stdout.strip().split()[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--polab-bin", default=os.environ.get("POLAB_BIN"), help="the polab binary (POLAB_BIN)")
    parser.add_argument("--runs", type=int, default=1000, help="runs, a multiple of 10 (10 groups)")
    parser.add_argument("--points", type=int, default=1000, help="points of each run's series")
    parser.add_argument(
        "--mlflow-points", type=int, default=0, help="points of each series in MLflow (0, the default: --points)"
    )
    parser.add_argument(
        "--trackers", default=",".join(TRACKERS), help="a comma-separated subset of " + ",".join(TRACKERS)
    )
    args = parser.parse_args()
    # Else MlflowClient.set_terminated prints the run's address (after one more request).
    os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    trackers = [t.strip() for t in args.trackers.split(",") if t.strip()]
    if unknown := set(trackers) - set(TRACKERS):
        parser.error(f"unknown trackers: {', '.join(sorted(unknown))}")
    if args.runs <= 0 or args.runs % GROUPS or args.runs > GROUPS * 1000:
        parser.error(f"--runs must be a multiple of {GROUPS} up to {GROUPS * 1000}")
    if "polab" in trackers and not args.polab_bin:
        parser.error("polab needs --polab-bin or POLAB_BIN")
    mlflow_points = args.mlflow_points or args.points
    data = Data([(g, s) for s in range(args.runs // GROUPS) for g in range(GROUPS)], args.points)

    versions = {
        "polab": f"{version([args.polab_bin, '--version'])} ({args.polab_bin})" if args.polab_bin else "",
        "fasttrackml": version([fml_binary(), "--version"]),
        "mlflow": mlflow.__version__,
    }
    columns: dict[str, dict[str, Cell]] = {}
    loads: dict[str, float] = {}
    notes = []
    work = Path(tempfile.mkdtemp(prefix="trackers-bench-"))
    try:
        for tracker in trackers:
            if tracker == "polab":
                loads[tracker], columns[tracker] = polab_tracker(args.polab_bin, work, data)
                continue
            port = free_port()
            if tracker == "mlflow":
                command, points = mlflow_server(str(work), port), mlflow_points
            else:
                command, points = fml_server(work, port), args.points
            loads[tracker], columns[tracker], said = mlflow_tracker(tracker, command, port, data, points)
            notes += said
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(
        f"R = {args.runs} runs, P = {args.points} points a series (MLflow: {mlflow_points}); "
        f"{os.cpu_count()} CPUs, {platform.machine()}; "
        + ", ".join(f"{TITLES[t]} {versions[t]}" for t in trackers)
        + "; SQLite stores; ms, median of 5 (fastest)"
    )
    print()
    print("| query | " + " | ".join(TITLES[t] for t in trackers) + " |")
    print("|---|" + "---:|" * len(trackers))
    for row in ROWS:
        print(f"| {row} | " + " | ".join(str(columns[t].get(row, Cell())) for t in trackers) + " |")
    print("| load, s | " + " | ".join(f"{loads[t]:.1f}" for t in trackers) + " |")
    for note in notes:
        print(f"\n{note}", end="")
    print()


if __name__ == "__main__":
    main()
