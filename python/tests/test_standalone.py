"""A run outside the queue against a real server: it starts its own job (POST /api/runs),
streams its batches, keeps its lease, and finishes; a server that is down loses nothing."""

from __future__ import annotations

import http.server
import json
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any, ClassVar

import gymnasium
import httpx
import pytest

import polab
from tests.conftest import Server, free_port, serve, token

LEASE_SECONDS = 3.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server whose leases run out in seconds: only a run that heartbeats outlives one."""
    yield from serve(tmp_path_factory.mktemp("server"), lease_seconds=LEASE_SECONDS)


def speed_cost(obs: Any, reward: float, terminated: bool, truncated: bool, info: Any) -> float:
    """Pendulum's cost: spinning faster than 4 rad/s."""
    return 1.0 if abs(obs[2]) > 4.0 else 0.0


def train(run: polab.Run, steps: int, test_episodes: int = 2) -> None:
    """Random actions on Pendulum-v1 (episodes of 200 steps), tests after each epoch."""
    env = polab.wrap(gymnasium.make("Pendulum-v1"), run, cost=speed_cost)
    test = polab.wrap(gymnasium.make("Pendulum-v1"), run, cost=speed_cost)
    env.reset(seed=run.seed)
    env.action_space.seed(run.seed)
    for step in range(1, steps + 1):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
        if step % run.epoch_steps == 0:
            with run.testing():
                for _ in range(test_episodes):
                    test.reset()
                    done = False
                    while not done:
                        _, _, terminated, truncated, _ = test.step(test.action_space.sample())
                        done = terminated or truncated


def test_a_wrapped_run_is_an_execution_with_its_series_and_summary(server, tmp_path):
    with polab.run(
        "pendulum",
        config={"lr": 0.001, "net": {"hidden": 64}},
        tags=["python"],
        seed=7,
        server=server.url,
        token=server.submitter,
        epoch_steps=400,
        directory=tmp_path / "run",
    ) as run:
        train(run, 1200)
    assert run.execution_id is not None
    client = polab.Client(server.url)
    detail = client.execution(run.execution_id)
    assert detail["state"] == "succeeded"
    assert detail["seed"] == 7
    assert detail["config"]["net"] == {"hidden": 64}
    assert client.experiment(detail["experiment_id"])["tags"] == ["python"]
    assert client.series(run.execution_id, "episode/length")["value"] == [200.0] * 6
    episode_cost = client.series(run.execution_id, "episode/cost")["value"]
    assert all(0 <= c <= 200 for c in episode_cost)
    returns = client.series(run.execution_id, "test/return")
    assert returns["idx"] == [0, 1, 2]
    assert returns["step"] == [400, 800, 1200]
    z = client.series(run.execution_id, "cumulative/cost")["value"][-1]
    assert z == pytest.approx(sum(episode_cost))
    assert client.executions(tag="python", params={"net.hidden": 64})["items"][0]["id"] == (
        run.execution_id
    )
    table = client.table(id=run.execution_id)
    columns = [c["key"] for c in table["columns"]]
    cells = table["rows"][0]["cells"]
    final = client.series(run.execution_id, "final/test/return")["value"]
    assert cells[columns.index("test/return")]["mean"] == pytest.approx(final[0])
    assert (tmp_path / "run" / "uploaded.json").exists()


def test_a_run_outlives_its_lease_by_heartbeats(server, tmp_path):
    with polab.run(
        "slow", server=server.url, token=server.submitter, directory=tmp_path / "run"
    ) as run:
        run.step(1.0)
        time.sleep(2.5 * LEASE_SECONDS)
        run.step(1.0)
    assert run.execution_id is not None
    execution = polab.Client(server.url).execution(run.execution_id)
    assert execution["state"] == "succeeded"
    assert polab.Client(server.url).series(run.execution_id, "cumulative/return")["value"] == [2.0]


def test_a_block_that_raises_fails_the_execution_with_its_message(server, tmp_path):
    def diverge() -> int | None:
        with polab.run(
            "boom", server=server.url, token=server.submitter, directory=tmp_path / "run"
        ) as run:
            run.step(1.0)
            time.sleep(0.5)
            raise FloatingPointError("the critic diverged")

    with pytest.raises(FloatingPointError):
        diverge()
    [execution] = polab.Client(server.url).executions(state="failed")["items"]
    assert execution["error"] == "FloatingPointError: the critic diverged"


def test_a_cancelled_run_says_so_and_ends_cancelled(server, tmp_path):
    client = polab.Client(server.url, server.submitter)
    with polab.run(
        "cancelled", server=server.url, token=server.submitter, directory=tmp_path / "run"
    ) as run:
        started = time.monotonic()
        while run.execution_id is None:
            assert time.monotonic() - started < 10, "the run never started on the server"
            time.sleep(0.05)
        client.cancel(client.execution(run.execution_id)["experiment_id"])
        while not run.cancelled and time.monotonic() - started < 3 * LEASE_SECONDS:
            run.step(0.0)
            time.sleep(0.05)
        assert run.cancelled, "a heartbeat brought the cancel"
    assert client.execution(run.execution_id)["state"] == "cancelled"


def test_a_batch_sent_again_is_stored_once(server):
    client = polab.Client(server.url, server.submitter)
    new = client.create_run("resent", tags=["resent"])
    assert new["attempt"] == 1
    attempt = polab.Client(server.url, new["token"])
    point: polab.types.Point = {"name": "x", "idx": 0, "step": 0, "wall_time": 0.0, "value": 1.0}
    assert attempt.upload(new["job_id"], 1, 0, [point])
    assert not attempt.upload(new["job_id"], 1, 0, [point])
    assert client.series(new["execution_id"], "x")["value"] == [1.0]
    attempt.finish(new["job_id"], 1, "succeeded")
    with pytest.raises(polab.Unauthorized, match="the attempt has ended"):
        attempt.upload(new["job_id"], 1, 1, [point])
    with pytest.raises(polab.Unauthorized):
        attempt.submit({"name": "an attempt token submits nothing"})


def test_a_run_whose_lease_ran_out_is_lost_and_may_not_write(server):
    client = polab.Client(server.url, server.submitter)
    new = client.create_run("silent")
    started = time.monotonic()
    while client.execution(new["execution_id"])["state"] == "running":
        assert time.monotonic() - started < 5 * LEASE_SECONDS, "the lease never ran out"
        time.sleep(0.2)
    assert client.execution(new["execution_id"])["state"] == "lost"
    assert client.jobs(new["experiment_id"])[0]["state"] == "failed", "a run is never requeued"
    with pytest.raises(polab.Unauthorized, match="the attempt has ended"):
        polab.Client(server.url, new["token"]).upload(new["job_id"], 1, 0, [])


def test_an_unreachable_server_loses_nothing_and_polab_upload_sends_it_later(server, tmp_path):
    directory = tmp_path / "run"
    down = f"http://127.0.0.1:{free_port()}"
    started = time.monotonic()
    with polab.run(
        "offline",
        tags=["later"],
        seed=2,
        server=down,
        token=server.submitter,
        epoch_steps=200,
        directory=directory,
    ) as run:
        train(run, 600, test_episodes=1)
    assert time.monotonic() - started < 10, "a server that is down does not hold the run up"
    assert run.execution_id is None
    assert json.loads((directory / "end.json").read_text())["outcome"] == "succeeded"
    assert not (directory / "uploaded.json").exists()
    uploaded = subprocess.run(
        [server.binary, "upload", directory, "--server", server.url, "--token", server.submitter],
        capture_output=True,
        text=True,
    )
    assert uploaded.returncode == 0, uploaded.stderr
    client = polab.Client(server.url)
    [execution] = client.executions(tag="later")["items"]
    assert execution["state"] == "succeeded"
    assert execution["seed"] == 2
    assert client.series(execution["id"], "cumulative/return")["idx"] == [0, 1, 2]
    assert client.series(execution["id"], "episode/length")["value"] == [200.0] * 3


def test_polab_upload_sends_a_held_run_only_when_asked_and_a_malformed_one_never(server, tmp_path):
    directory = tmp_path / "run"
    with polab.run(
        "held",
        tags=["held"],
        server=server.url,
        token=server.submitter,
        epoch_steps=200,
        directory=directory,
    ) as run:
        train(run, 400, test_episodes=1)
    assert (directory / "uploaded.json").exists()

    def upload(*flags: str) -> subprocess.CompletedProcess[str]:
        command = [
            server.binary,
            "upload",
            directory,
            *flags,
            "--server",
            server.url,
            "--token",
            server.submitter,
        ]
        return subprocess.run(command, capture_output=True, text=True)

    refused = upload()
    assert refused.returncode == 1
    assert f"as execution {run.execution_id}: --again" in refused.stderr, refused.stderr
    client = polab.Client(server.url)
    assert client.executions(tag="held")["total"] == 1
    assert upload("--again").returncode == 0
    assert client.executions(tag="held")["total"] == 2

    (directory / "batches" / "00000001.json").write_text('{"points": [{"name": "x"}]}')
    broken = upload("--again")
    assert broken.returncode == 1
    assert "00000001.json" in broken.stderr, broken.stderr
    assert client.executions(tag="held")["total"] == 2, "a malformed run stores nothing"


def test_a_server_that_comes_up_late_gets_the_whole_run(tmp_path):
    port = free_port()
    submitter = token(tmp_path, "submitter")
    with polab.run(
        "late",
        tags=["late"],
        server=f"http://127.0.0.1:{port}",
        token=submitter,
        directory=tmp_path / "run",
    ) as run:
        run.step(1.0)
        time.sleep(1.0)  # the run goes on while its start is retried
        servers = serve(tmp_path, port=port)
        late = next(servers)
        run.step(1.0)
    try:
        assert run.execution_id is not None
        client = polab.Client(late.url)
        assert client.execution(run.execution_id)["state"] == "succeeded"
        assert client.series(run.execution_id, "cumulative/return")["value"] == [2.0]
    finally:
        servers.close()


class LosesFirstAnswer(http.server.BaseHTTPRequestHandler):
    """Passes requests on to the server, but drops the answer to the first batch: the
    connection closes as if the network failed after the server stored it."""

    upstream: ClassVar[str] = ""
    sent: ClassVar[list[int]] = []

    def do_GET(self) -> None:
        self.forward()

    def do_POST(self) -> None:
        self.forward()

    def forward(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        headers = {
            k: v for k, v in self.headers.items() if k.lower() in ("authorization", "content-type")
        }
        answer = httpx.request(
            self.command, self.upstream + self.path, content=body, headers=headers
        )
        if self.path.endswith("/batches"):
            self.sent.append(json.loads(body)["seq"])
            if self.sent == [0]:
                self.close_connection = True
                return
        self.send_response(answer.status_code)
        self.send_header("Content-Type", answer.headers.get("content-type", "application/json"))
        self.send_header("Content-Length", str(len(answer.content)))
        self.end_headers()
        self.wfile.write(answer.content)

    def log_message(self, format: str, *args: Any) -> None:
        pass


def test_a_batch_whose_answer_was_lost_is_sent_again_and_stored_once(server, tmp_path):
    LosesFirstAnswer.upstream = server.url
    proxy = http.server.ThreadingHTTPServer(("127.0.0.1", 0), LosesFirstAnswer)
    threading.Thread(target=proxy.serve_forever, daemon=True).start()
    try:
        with polab.run(
            "resent",
            server=f"http://127.0.0.1:{proxy.server_port}",
            token=server.submitter,
            epoch_steps=200,
            directory=tmp_path / "run",
        ) as run:
            train(run, 400, test_episodes=1)
    finally:
        proxy.shutdown()
    assert LosesFirstAnswer.sent[:2] == [0, 0], "the batch went again"
    assert run.execution_id is not None
    client = polab.Client(server.url)
    assert client.execution(run.execution_id)["state"] == "succeeded"
    assert client.series(run.execution_id, "episode/length")["idx"] == [200, 400]
    assert [e["body"]["event"] for e in client.events(run.execution_id)] == ["started", "finished"]
