"""Metric ingest from Python, the same points four ways, one after the other in one process:

- polab's wrapper (`polab.run(...).log(...)`, streamed in the background) to `polab serve`;
- polab's client (`Client.upload`, numbered batches of 1000) to `polab serve`;
- MLflow's client (`log_batch`, batches of 1000, MLflow's most) to an MLflow tracking server;
- MLflow's client to FastTrackML (`fml server`), the MLflow-compatible server built for speed.

Every server runs on a fresh SQLite file on this machine; each way logs RUNS runs of METRICS
series of POINTS points, one run at a time, and a way's time ends when its server holds every
point (read back and counted). Usage, from a virtualenv with mlflow, fasttrackml (its `fml`
binary) and polab's package (pip install ./python):

    python bench/python_ingest.py --polab target/release/polab [--runs 4] [--metrics 4] [--points 25000]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import polab
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient
from mlflow_ingest import free_port, mlflow_server

BATCH = 1000


def wait_for(answers: Callable[[], object], what: str) -> None:
    for _ in range(600):
        try:
            answers()
            return
        except Exception:
            time.sleep(0.1)
    raise SystemExit(f"{what} never answered")


@contextmanager
def server(command: list[str], env: dict[str, str] | None = None) -> Iterator[None]:
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, **(env or {})}
    )
    try:
        yield
    finally:
        process.terminate()
        process.wait()


def values(args: argparse.Namespace) -> Iterator[tuple[str, int, float]]:
    for step in range(args.points):
        for m in range(args.metrics):
            yield f"bench/m{m}", step, float(step * (m + 1))


def polab_ways(args: argparse.Namespace, work: Path) -> dict[str, float]:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    db = f"sqlite://{work}/polab.db"
    token = subprocess.run(
        [args.polab, "token", "create", "--role", "submitter", "--database-url", db],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    times: dict[str, float] = {}
    with server(
        [args.polab, "serve"], {"POLAB_DATABASE_URL": db, "POLAB_BIND": f"127.0.0.1:{port}", "RUST_LOG": "warn"}
    ):
        client = polab.Client(url, token)
        wait_for(client.health, "polab serve")

        started = time.perf_counter()
        executions = []
        for r in range(args.runs):
            with polab.run(
                f"wrapper {r}", server=url, token=token, directory=work / f"run-{r}", close_timeout=600
            ) as run:
                for name, step, value in values(args):
                    run.log(name, value, step=step)
            executions.append(run.execution_id)
        held = sum(
            len(client.series(e, f"bench/m{m}")["value"])
            for e in executions
            if e is not None
            for m in range(args.metrics)
        )
        assert held == args.runs * args.metrics * args.points, held
        times["polab wrapper -> polab serve"] = time.perf_counter() - started

        started = time.perf_counter()
        for r in range(args.runs):
            new = client.create_run(f"client {r}")
            runner = polab.Client(url, new["token"])
            batch: list[polab.types.Point] = []
            seq = 0
            for name, step, value in values(args):
                batch.append({"name": name, "idx": step, "step": step, "wall_time": 0.0, "value": value})
                if len(batch) == BATCH:
                    runner.upload(new["job_id"], new["attempt"], seq, batch)
                    batch, seq = [], seq + 1
            if batch:
                runner.upload(new["job_id"], new["attempt"], seq, batch)
            runner.finish(new["job_id"], new["attempt"], "succeeded")
            held = len(client.series(new["execution_id"], "bench/m0")["value"])
            assert held == args.points, held
        times["polab client -> polab serve"] = time.perf_counter() - started
    return times


def mlflow_way(tracking: str, args: argparse.Namespace) -> float:
    client = MlflowClient(tracking_uri=tracking)
    wait_for(lambda: client.search_experiments(), tracking)
    experiment = client.create_experiment(f"ingest {time.time()}")
    started = time.perf_counter()
    for _ in range(args.runs):
        run_id = client.create_run(experiment).info.run_id
        batch: list[Metric] = []
        stamp = int(time.time() * 1000)
        for name, step, value in values(args):
            batch.append(Metric(name, value, stamp, step))
            if len(batch) == BATCH:
                client.log_batch(run_id, metrics=batch)
                batch = []
        if batch:
            client.log_batch(run_id, metrics=batch)
        client.set_terminated(run_id)
        held = len(client.get_metric_history(run_id, "bench/m0"))
        assert held == args.points, held
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--polab", required=True, help="the polab binary (a release build)")
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--metrics", type=int, default=4)
    parser.add_argument("--points", type=int, default=25_000, help="points per series")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="ingest-bench-"))
    try:
        times = polab_ways(args, work)
        port = free_port()
        with server(mlflow_server(str(work), port)):
            times["mlflow client -> mlflow server"] = mlflow_way(f"http://127.0.0.1:{port}", args)
        fml = shutil.which("fml") or str(Path(sys.executable).parent / "fml")
        port = free_port()
        with server(
            [
                fml,
                "server",
                "--listen-address",
                f"127.0.0.1:{port}",
                "--database-uri",
                f"sqlite://{work}/fml.db",
                "--default-artifact-root",
                f"{work}/fml-artifacts",
            ]
        ):
            times["mlflow client -> fasttrackml"] = mlflow_way(f"http://127.0.0.1:{port}", args)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    total = args.runs * args.metrics * args.points
    base = times["mlflow client -> mlflow server"]
    print(f"{args.runs} runs x {args.metrics} series x {args.points} points = {total} points, one run at a time")
    print(f"| {'client -> server':<32} | {'seconds':>8} | {'points/s':>9} | {'vs MLflow':>9} |")
    print(f"|{'-' * 34}|{'-' * 10}:|{'-' * 10}:|{'-' * 10}:|")
    for way, seconds in times.items():
        print(f"| {way:<32} | {seconds:8.2f} | {total / seconds:9.0f} | {base / seconds:8.1f}x |")


if __name__ == "__main__":
    main()
