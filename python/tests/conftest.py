"""The real server for the tests: ``polab serve`` from the binary that POLAB_BIN names, over a
fresh SQLite file, on a free port."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest


@dataclass
class Server:
    """A running ``polab serve`` and tokens of each role."""

    url: str
    binary: Path
    submitter: str
    worker: str
    admin: str


def binary() -> Path:
    """The polab binary that POLAB_BIN names; the test fails without one."""
    path = os.environ.get("POLAB_BIN")
    if not path or not Path(path).is_file():
        pytest.fail(
            "POLAB_BIN must name the polab binary (cargo build -p polab-cli; "
            f"POLAB_BIN=target/debug/polab): it is {path!r}",
            pytrace=False,
        )
    return Path(path)


def work_args(server: Server, directory: Path, *flags: str) -> list[str | Path]:
    """The command line of ``polab work`` on ``server``'s queue, with its work directory."""
    args: list[str | Path] = [server.binary, "work", "--server", server.url]
    return [*args, "--token", server.worker, "--work-dir", directory, *flags]


def database(directory: Path) -> str:
    """The URL of the SQLite store in ``directory``."""
    return f"sqlite://{directory / 'polab.db'}"


def token(directory: Path, role: str) -> str:
    """A new token of ``role`` in the store in ``directory`` (made if need be), as
    ``polab token create`` prints it."""
    out = subprocess.run(
        [binary(), "token", "create", "--role", role, "--database-url", database(directory)],
        check=True,
        capture_output=True,
        text=True,
    )
    return out.stdout.strip()


def free_port() -> int:
    """A port nothing listens on (now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve(
    directory: Path, lease_seconds: float = 60.0, port: int | None = None
) -> Generator[Server, None, None]:
    """Serves the store in ``directory`` (on ``port``, a free one when absent) until the
    generator is closed, then stops the server with SIGTERM."""
    submitter, worker, admin = (token(directory, r) for r in ("submitter", "worker", "admin"))
    port = port or free_port()
    url = f"http://127.0.0.1:{port}"
    args = ["serve", "--database-url", database(directory), "--bind", f"127.0.0.1:{port}"]
    args += ["--lease-seconds", str(lease_seconds)]
    process = subprocess.Popen([binary(), *args], env={**os.environ, "RUST_LOG": "warn"})
    try:
        started = time.monotonic()
        while True:
            try:
                if httpx.get(f"{url}/api/health", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert process.poll() is None, f"polab serve exited with {process.returncode}"
            assert time.monotonic() - started < 30, "polab serve never answered"
            time.sleep(0.1)
        yield Server(url, binary(), submitter, worker, admin)
    finally:
        process.terminate()
        process.wait(10)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server per test module, so that a module's claims take only its own jobs."""
    yield from serve(tmp_path_factory.mktemp("server"))
