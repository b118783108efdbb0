"""Artifacts through the client: a tiny agent job run by ``polab work`` leaves checkpoints and
policies in the server's store; the client lists them, downloads them checked against their
SHA-256, reads the policy, and an admin deletes the experiment with them."""

from __future__ import annotations

import hashlib
import json
import subprocess
import tarfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

import polab
from polab.client import SHA256_HEADER, verify_sha256
from tests.conftest import Server, serve, work_args

# Six epochs of 500 steps of polab's agent, a few seconds of training (as platform_cli.rs's).
TINY: dict[str, Any] = {
    "name": "tiny",
    "tags": ["artifacts"],
    "seeds": [3],
    "config": {
        "env": "POCanon16-v0",
        "steps": 3000,
        "epoch_length": 500,
        "pretrain_steps": 100,
        "eval_episodes": 2,
        "final_eval_episodes": 2,
        "agent": {"batch_size": 16, "encoder": {"kind": "mlp", "hidden": 16, "layers": 1}},
    },
}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("store")


@pytest.fixture(scope="module")
def server(store: Path) -> Iterator[Server]:
    """A server of its own, whose artifacts (``artifacts/`` beside its SQLite file) the tests
    look into."""
    yield from serve(store)


@pytest.fixture(scope="module")
def trained(server: Server, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The tiny job, run to its end by a worker: its experiment, job and execution."""
    client = polab.Client(server.url, server.submitter)
    experiment = client.submit(TINY)
    work = tmp_path_factory.mktemp("work")
    done = subprocess.run(
        work_args(server, work, "--exit-when-idle"), capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    [job] = client.jobs(experiment["id"])
    assert job["state"] == "succeeded", job["error"]
    [execution] = client.executions(experiment=experiment["id"])["items"]
    return {"experiment": experiment, "job": job, "execution": execution}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_finished_job_leaves_checkpoints_and_policies_newest_first(server, trained):
    client = polab.Client(server.url)
    job, execution = trained["job"], trained["execution"]
    held = client.artifacts(execution["id"])
    kinds = {a["kind"] for a in held}
    assert kinds == {"checkpoint", "policy"}, held
    assert all(a["job_id"] == job["id"] and a["execution_id"] == execution["id"] for a in held)
    steps = [a["step"] for a in held]
    assert steps == sorted(steps, reverse=True), "newest step first"
    assert steps[0] == 3000, "the final snapshot, at the run's last step"
    assert all(len(a["sha256"]) == 64 and a["size"] > 0 for a in held)
    policies = client.job_artifacts(job["id"], kind="policy")
    assert policies == [a for a in held if a["kind"] == "policy"]
    assert client.job_artifacts(job["id"]) == held
    with pytest.raises(polab.BadRequest):
        client.job_artifacts(job["id"], kind="weights")  # type: ignore[arg-type]


def test_the_policy_downloads_and_reads_as_the_jobs_configuration_and_actor(
    server, trained, tmp_path
):
    client = polab.Client(server.url)
    job, execution = trained["job"], trained["execution"]
    [final, *earlier] = client.job_artifacts(job["id"], kind="policy")
    # Into a directory: under the server's name for it.
    path = client.download_policy(execution["id"], tmp_path)
    assert path == tmp_path / f"polab-job{job['id']}-policy-{final['step']}.tar"
    assert sha256(path) == final["sha256"]
    assert path.stat().st_size == final["size"]
    policy = polab.load_policy(path)
    assert policy.config["env"] == job["env"] == "POCanon16-v0"
    assert policy.config["seed"] == 3
    assert policy.config["agent"]["encoder"]["hidden"] == 16
    assert len(policy.actor_bytes) > 0
    assert policy.path == path
    # polab eval runs it (Python only reads it): on the run's seed, its final evaluation again.
    evaluated = subprocess.run(
        [server.binary, "eval", "--policy", path, "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    summary = json.loads(evaluated.stdout)
    assert summary["env"] == job["env"]
    final_return = client.series(execution["id"], "final/test/return")["value"]
    assert final_return == [pytest.approx(summary["return"]["mean"])]
    # An earlier one by its step, to a file named here.
    older = client.download_policy(execution["id"], tmp_path / "older.tar", step=earlier[0]["step"])
    assert older == tmp_path / "older.tar"
    assert sha256(older) == earlier[0]["sha256"]
    with pytest.raises(polab.NotFound, match="no policy at step 7"):
        client.download_policy(execution["id"], tmp_path / "none.tar", step=7)
    assert not (tmp_path / "none.tar").exists()


def test_a_checkpoint_downloads_whole_and_checked(server, trained, tmp_path):
    client = polab.Client(server.url)
    checkpoint = next(
        a for a in client.artifacts(trained["execution"]["id"]) if a["kind"] == "checkpoint"
    )
    path = client.download_artifact(checkpoint["id"], tmp_path / "checkpoint.tar")
    assert path == tmp_path / "checkpoint.tar"
    assert sha256(path) == checkpoint["sha256"]
    assert path.stat().st_size == checkpoint["size"]
    with tarfile.open(path) as tar:
        assert any(name.startswith("checkpoint/") for name in tar.getnames())
    with pytest.raises(polab.NotFound):
        client.download_artifact(10**9, tmp_path / "missing.tar")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.tar"]


def test_a_download_whose_hash_is_not_the_servers_raises_and_leaves_no_file(
    server, trained, tmp_path
):
    with pytest.raises(polab.Corrupt, match="SHA-256 is ab, the server's is AC"):
        verify_sha256("AC", "ab")
    verify_sha256("AB", "ab")  # hex of either case

    client = polab.Client(server.url)
    [checkpoint, *_] = client.job_artifacts(trained["job"]["id"], kind="checkpoint")

    def corrupt(answer: httpx.Response) -> None:
        # The header as a proxy that mangled the bytes would leave it: another hash.
        answer.headers[SHA256_HEADER] = hashlib.sha256(b"other bytes").hexdigest()

    client._http.event_hooks = {"response": [corrupt]}
    with pytest.raises(polab.Corrupt) as raised:
        client.download_artifact(checkpoint["id"], tmp_path / "checkpoint.tar")
    assert raised.value.status == 200
    assert checkpoint["sha256"] in raised.value.message, "the bytes' own hash is named"
    assert list(tmp_path.iterdir()) == [], "no file, whole or partial"
    with pytest.raises(polab.Corrupt):
        client.download_policy(trained["execution"]["id"], tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_an_admin_deletes_an_experiment_with_its_artifacts_but_not_while_a_job_runs(
    server, store, trained, tmp_path
):
    admin = polab.Client(server.url, server.admin)
    experiment, execution = trained["experiment"], trained["execution"]
    objects = store / "artifacts" / "experiments" / str(experiment["id"])
    assert any(p.is_file() for p in objects.rglob("*")), "the artifacts are in the store"

    # A job that runs (claimed here, as a worker would) holds its experiment back.
    running = polab.Client(server.url, server.submitter).submit({**TINY, "name": "running"})
    http = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.worker}"})
    claim = http.post("/api/jobs/claim", json={"worker": "test", "version": "test"}).json()["claim"]
    assert claim is not None
    with pytest.raises(polab.NotFound, match="no policy yet"):
        admin.download_policy(claim["execution_id"], tmp_path / "policy.tar")
    assert not (tmp_path / "policy.tar").exists()
    with pytest.raises(polab.Busy, match="running jobs"):
        admin.delete_experiment(running["id"])
    worker = polab.Client(server.url, server.worker)
    worker.finish(claim["job_id"], claim["attempt"], "cancelled")
    admin.delete_experiment(running["id"])

    with pytest.raises(polab.Forbidden):
        polab.Client(server.url, server.submitter).delete_experiment(experiment["id"])
    assert admin.execution(execution["id"])["id"] == execution["id"]
    admin.delete_experiment(experiment["id"])
    with pytest.raises(polab.NotFound):
        admin.execution(execution["id"])
    with pytest.raises(polab.NotFound):
        admin.artifacts(execution["id"])
    with pytest.raises(polab.NotFound):
        admin.download_policy(execution["id"], tmp_path)
    with pytest.raises(polab.NotFound):
        admin.experiment(experiment["id"])
    with pytest.raises(polab.NotFound):
        admin.delete_experiment(experiment["id"])
    assert not any(p.is_file() for p in objects.rglob("*")), "its objects left the store"
    assert list(tmp_path.iterdir()) == []
