"""The real server for the tests: ``polab serve`` from the binary that POLAB_BIN names, over a
fresh SQLite file, on a free port."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest


@dataclass
class Server:
    """A running ``polab serve`` and tokens of each role."""

    url: str
    binary: Path
    database: str
    submitter: str
    worker: str
    admin: str

    def token(self, role: str) -> str:
        """A new token of ``role``, made by ``polab token create``."""
        out = subprocess.run(
            [self.binary, "token", "create", "--role", role, "--database-url", self.database],
            check=True,
            capture_output=True,
            text=True,
        )
        return out.stdout.strip()


def binary() -> Path:
    path = os.environ.get("POLAB_BIN")
    if not path or not Path(path).is_file():
        pytest.fail(
            "POLAB_BIN must name the polab binary (cargo build -p polab-cli; "
            f"POLAB_BIN=target/debug/polab): it is {path!r}",
            pytrace=False,
        )
    return Path(path)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve(tmp: Path, lease_seconds: float = 60.0) -> Iterator[Server]:
    """Starts a server and stops it (SIGTERM) afterwards."""
    polab = binary()
    database = f"sqlite://{tmp / 'polab.db'}"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    args = ["serve", "--database-url", database, "--bind", f"127.0.0.1:{port}"]
    args += ["--lease-seconds", str(lease_seconds)]
    process = subprocess.Popen([polab, *args], env={**os.environ, "RUST_LOG": "warn"})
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
        server = Server(url, polab, database, "", "", "")
        server.submitter = server.token("submitter")
        server.worker = server.token("worker")
        server.admin = server.token("admin")
        yield server
    finally:
        process.terminate()
        process.wait(10)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server per test module, so that a module's claims take only its own jobs."""
    yield from serve(tmp_path_factory.mktemp("server"))
