"""The baseline of `polab bench ingest`: metric points per second into an MLflow tracking server.

Starts `mlflow server` on a fresh SQLite backend store, then WORKERS threads each log POINTS
points to a run of their own with `log_batch` (MLflow takes at most 1000 metrics per batch), and
reads one run's series back with `get_metric_history`. Usage, from a virtualenv with mlflow:

    python bench/mlflow_ingest.py [--points 20000] [--workers 4]
"""

import argparse
import socket
import subprocess
import sys
import tempfile
import threading
import time

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mlflow_server(work: str, port: int) -> list[str]:
    """The command line of an MLflow tracking server on a fresh SQLite store in ``work``."""
    return [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
            "--backend-store-uri", f"sqlite:///{work}/mlflow.db",
            "--default-artifact-root", f"{work}/artifacts", "--workers", "2"]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=20_000, help="points per worker")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--batch", type=int, default=1000)
    args = parser.parse_args()
    work = tempfile.mkdtemp(prefix="mlflow-bench-")
    port = free_port()
    server = subprocess.Popen(
        mlflow_server(work, port),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        client = MlflowClient(tracking_uri=f"http://127.0.0.1:{port}")
        for _ in range(600):
            try:
                experiment = client.create_experiment("ingest benchmark")
                break
            except Exception:
                time.sleep(0.1)
        runs = [client.create_run(experiment).info.run_id for _ in range(args.workers)]

        def upload(run_id: str) -> None:
            for start in range(0, args.points, args.batch):
                metrics = [
                    Metric("bench/value", float(i), int(time.time() * 1000), i)
                    for i in range(start, min(start + args.batch, args.points))
                ]
                client.log_batch(run_id, metrics=metrics)

        started = time.perf_counter()
        threads = [threading.Thread(target=upload, args=(r,)) for r in runs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        seconds = time.perf_counter() - started
        total = args.points * args.workers
        print(
            f"mlflow: {total} points from {args.workers} workers in batches of {args.batch}: "
            f"{seconds:.2f} s, {total / seconds:.0f} points/s"
        )
        started = time.perf_counter()
        history = client.get_metric_history(runs[0], "bench/value")
        assert len(history) == args.points, len(history)
        print(
            f"mlflow: the full series of {args.points} points read back in "
            f"{(time.perf_counter() - started) * 1e3:.1f} ms"
        )
    finally:
        server.terminate()
        server.wait()


if __name__ == "__main__":
    main()
