"""A client of polab's server: experiments, executions, their series and artifacts, and the
results service."""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypedDict, cast

import httpx

from .errors import Busy, Corrupt, Fenced, PolabError, Unreachable, for_status
from .types import (
    Artifact,
    ArtifactKind,
    ExecutionDetail,
    ExecutionState,
    Experiment,
    GroupSeries,
    Job,
    NewRun,
    Outcome,
    Page,
    Point,
    RunEvent,
    Series,
    SummaryTable,
)

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

if TYPE_CHECKING:
    import pandas as pd
    from typing_extensions import Unpack

Query = list[tuple[str, str | int | float | bool | None]]
XAxis = Literal["step", "index", "wall_time", "episode"]

SHA256_HEADER = "x-polab-sha256"
"""The header that carries a downloaded artifact's SHA-256 (hex)."""
CHUNK = 1 << 20
"""The bytes a download writes at a time."""


class Filters(TypedDict, total=False):
    """The filters, sort and page of every read over executions (``GET /api/executions``).

    ``params`` filters by hyperparameter: ``{"agent.cost_limit": 20}`` is
    ``param.agent.cost_limit=20``; each value is sent as JSON. ``where`` filters by results:
    ``["final/test/return>100", "max(test/cost)<=25"]``, each ``SPEC OP NUMBER`` with SPEC a
    series' last value (``NAME``), ``max(NAME)``, ``min(NAME)``, ``mean(NAME)`` or
    ``mean(NAME,K)`` (its last K points) and OP one of ``< <= > >= = !=``. ``sort`` takes a SPEC
    too, as ``metric.SPEC`` (``sort="-metric.final/test/return"``), and ``columns`` lists SPECs
    whose figures each execution of the list then carries in its ``metrics``.
    """

    id: int
    experiment: int
    env: str
    encoder: str
    state: ExecutionState
    tag: str
    params: Mapping[str, Any]
    where: Sequence[str]
    sort: str
    columns: Sequence[str]
    limit: int
    offset: int


def _value(value: Any) -> str:
    """A query value: strings as they are, booleans and numbers as JSON."""
    return value if isinstance(value, str) else json.dumps(value)


def _filter_query(filters: Filters) -> Query:
    query: Query = []
    for key, value in filters.items():
        if key == "params":
            params = cast(Mapping[str, Any], value)
            query += [(f"param.{path}", json.dumps(v)) for path, v in params.items()]
        elif key == "where":
            # A query pair splits at its first `=`; the server reads the text back whole.
            for condition in cast(Sequence[str], value):
                name, _, number = f"metric.{condition}".partition("=")
                query.append((name, number))
        elif key == "columns":
            query += [("column", spec) for spec in cast(Sequence[str], value)]
        else:
            query.append((key, _value(value)))
    return query


def _frame(data: Any) -> pd.DataFrame:
    """A DataFrame of ``data``: pandas is needed by the ``*_frame`` methods alone."""
    try:
        import pandas as pd
    except ImportError as e:
        raise ImportError("DataFrames need pandas: pip install 'polab[pandas]'") from e
    return pd.DataFrame(data)


def _group_by(paths: Sequence[str] | None) -> Query:
    # An empty list is one group of all; None lets the server collapse only the seeds.
    return [] if paths is None else [("group_by", ",".join(paths))]


class Client:
    """A client of a polab server.

    ``server`` is its address (``http://127.0.0.1:8080``); ``token`` an API token, needed to
    submit and cancel (a submitter's) and to read where the server protects reads. Methods
    return the server's JSON as typed dictionaries; the ``*_frame`` methods return pandas
    DataFrames (``pip install 'polab[pandas]'``). Every failure raises a
    :class:`~polab.PolabError` with the HTTP status and the server's message.
    """

    def __init__(self, server: str, token: str | None = None, *, timeout: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server = server.rstrip("/")
        self._http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)

    def close(self) -> None:
        """Closes the connections."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _request(
        self, method: str, path: str, *, query: Query | None = None, body: Any = None
    ) -> httpx.Response:
        try:
            answer = self._http.request(method, path, params=query, json=body)
        except httpx.TransportError as e:
            raise Unreachable(f"{self.server}: {e}") from e
        _raise_for(answer)
        return answer

    def _download(self, path: str, to: str | os.PathLike[str], query: Query | None = None) -> Path:
        """Streams ``path``'s bytes into the file ``to`` (or, where ``to`` is a directory, into
        the file the server names there), hashing them as they come; they are kept only if
        their SHA-256 is the one the answer's header names."""
        try:
            with self._http.stream("GET", path, params=query) as answer:
                if answer.is_error:
                    answer.read()
                    _raise_for(answer)
                target = Path(to)
                if target.is_dir():
                    target /= _file_name(answer) or Path(path).name
                expected = answer.headers.get(SHA256_HEADER)
                if not expected:
                    message = f"{path}: the answer names no SHA-256 ({SHA256_HEADER})"
                    raise PolabError(message, answer.status_code)
                # A partial file beside the target, renamed over it once whole and checked.
                partial = target.with_name(f".{target.name}.{os.getpid()}.part")
                try:
                    digest = hashlib.sha256()
                    with partial.open("wb") as f:
                        for chunk in answer.iter_bytes(CHUNK):
                            digest.update(chunk)
                            f.write(chunk)
                    verify_sha256(expected, digest.hexdigest(), path, answer.status_code)
                    partial.replace(target)
                except BaseException:
                    partial.unlink(missing_ok=True)
                    raise
        except httpx.TransportError as e:
            raise Unreachable(f"{self.server}: {e}") from e
        return target

    def _json(self, method: str, path: str, *, query: Query | None = None, body: Any = None) -> Any:
        return self._request(method, path, query=query, body=body).json()

    # Experiments.

    def health(self) -> dict[str, str]:
        """The server's status, version and store."""
        return cast(dict[str, str], self._json("GET", "/api/health"))

    def submit(self, experiment: Mapping[str, Any] | str | os.PathLike[str]) -> Experiment:
        """Submits an experiment: a dict, or the path of a TOML file as ``polab submit`` takes.

        The grid and seeds expand into queued jobs; nothing is stored unless every
        configuration is valid.
        """
        if isinstance(experiment, Mapping):
            spec = dict(experiment)
        else:
            with Path(experiment).open("rb") as f:
                spec = tomllib.load(f)
        return cast(Experiment, self._json("POST", "/api/experiments", body=spec))

    def experiments(self) -> list[Experiment]:
        """Every experiment with its job counts."""
        return cast(list[Experiment], self._json("GET", "/api/experiments"))

    def experiment(self, experiment_id: int) -> Experiment:
        """One experiment with its job counts."""
        return cast(Experiment, self._json("GET", f"/api/experiments/{experiment_id}"))

    def jobs(self, experiment_id: int) -> list[Job]:
        """The jobs of an experiment."""
        return cast(list[Job], self._json("GET", f"/api/experiments/{experiment_id}/jobs"))

    def cancel(self, experiment_id: int) -> Experiment:
        """Cancels an experiment: queued jobs at once, running ones at their next heartbeat."""
        path = f"/api/experiments/{experiment_id}/cancel"
        return cast(Experiment, self._json("POST", path))

    def delete_experiment(self, experiment_id: int) -> None:
        """Deletes an experiment (an admin's token): its jobs, executions, metrics, events and
        artifacts. Raises :class:`~polab.errors.Busy` while a job of it runs (cancel it and
        let its jobs end first)."""
        try:
            self._request("DELETE", f"/api/experiments/{experiment_id}")
        except Fenced as e:
            raise Busy(e.message, e.status) from None

    # Executions.

    def executions(self, **filters: Unpack[Filters]) -> Page:
        """A page of executions, filtered, sorted (``sort="-id"`` by default) and paged."""
        query = _filter_query(filters)
        return cast(Page, self._json("GET", "/api/executions", query=query))

    def executions_frame(self, **filters: Unpack[Filters]) -> pd.DataFrame:
        """:meth:`executions`' page as a DataFrame, one row per execution, with a column for
        each of ``columns``' figures."""
        rows = [
            {**{k: v for k, v in e.items() if k != "metrics"}, **e.get("metrics", {})}
            for e in self.executions(**filters)["items"]
        ]
        return _frame(rows)

    def execution(self, execution_id: int) -> ExecutionDetail:
        """One execution with its resolved configuration and its series' names and lengths."""
        return cast(ExecutionDetail, self._json("GET", f"/api/executions/{execution_id}"))

    def series(self, execution_id: int, name: str) -> Series:
        """One metric series of an execution, in full (empty if it has none by that name)."""
        path = f"/api/executions/{execution_id}/series"
        return cast(Series, self._json("GET", path, query=[("name", name)]))

    def series_frame(self, execution_id: int, name: str) -> pd.DataFrame:
        """:meth:`series` as a DataFrame with columns idx, step, wall_time and value."""
        series = self.series(execution_id, name)
        return _frame({k: v for k, v in series.items() if k != "name"})

    def events(self, execution_id: int) -> list[RunEvent]:
        """The run events of an execution, with the batch each came in."""
        return cast(list[RunEvent], self._json("GET", f"/api/executions/{execution_id}/events"))

    # Artifacts: checkpoints and policies in the server's object store.

    def artifacts(self, execution_id: int) -> list[Artifact]:
        """The artifacts of an execution's run (its job's, earlier attempts' included),
        newest step first."""
        path = f"/api/executions/{execution_id}/artifacts"
        return cast(list[Artifact], self._json("GET", path))

    def job_artifacts(self, job_id: int, kind: ArtifactKind | None = None) -> list[Artifact]:
        """A job's artifacts, newest step first; only checkpoints or policies where ``kind``
        names one."""
        query: Query = [] if kind is None else [("kind", kind)]
        return cast(list[Artifact], self._json("GET", f"/api/jobs/{job_id}/artifacts", query=query))

    def download_artifact(self, artifact_id: int, path: str | os.PathLike[str]) -> Path:
        """Downloads an artifact (a tar) to the file ``path``, or into the directory ``path``
        under the server's name for it (``polab-jobJ-KIND-STEP.tar``); returns the file.

        The bytes stream to disk and are checked against the SHA-256 the server sends: a
        mismatch raises :class:`~polab.errors.Corrupt` and leaves no file.
        """
        return self._download(f"/api/artifacts/{artifact_id}", path)

    def download_policy(
        self, execution_id: int, path: str | os.PathLike[str], step: int | None = None
    ) -> Path:
        """Downloads an execution's policy (a tar of ``config.json`` and ``actor.bpk``, what
        ``polab eval`` runs and :func:`polab.load_policy` reads) as :meth:`download_artifact`
        does: the latest, the final one once the run has ended, or the one checkpointed at
        ``step``. Raises :class:`~polab.errors.NotFound` when there is none."""
        query: Query = [] if step is None else [("step", step)]
        return self._download(f"/api/executions/{execution_id}/policy", path, query)

    # Results over the filtered executions.

    def metrics(self, **filters: Unpack[Filters]) -> list[str]:
        """The metric names that the filtered executions hold."""
        return cast(list[str], self._json("GET", "/api/metrics", query=_filter_query(filters)))

    def vocabulary(self) -> dict[str, Any]:
        """The API's words: job and execution states, sort keys, the metrics polab records."""
        return cast(dict[str, Any], self._json("GET", "/api/vocabulary"))

    def aggregate(
        self,
        metric: str,
        *,
        x: XAxis | None = None,
        group_by: Sequence[str] | None = None,
        buckets: int | None = None,
        **filters: Unpack[Filters],
    ) -> list[GroupSeries]:
        """A metric over the filtered executions per group of settings and per x: mean,
        sample std, min, max and count.

        ``group_by`` names setting paths; ``[]`` is one group of all; ``None`` groups by every
        varying setting but the seed. ``buckets`` downsamples x.
        """
        query = _aggregation_query(metric, x, group_by, buckets) + _filter_query(filters)
        return cast(list[GroupSeries], self._json("GET", "/api/aggregate", query=query))

    def aggregate_frame(
        self,
        metric: str,
        *,
        x: XAxis | None = None,
        group_by: Sequence[str] | None = None,
        buckets: int | None = None,
        **filters: Unpack[Filters],
    ) -> pd.DataFrame:
        """:meth:`aggregate` as one long DataFrame: the group's settings as columns, then
        executions, x, mean, std, min, max and count."""
        groups = self.aggregate(metric, x=x, group_by=group_by, buckets=buckets, **filters)
        columns = ("x", "mean", "std", "min", "max", "count")
        return _frame(
            [
                {**g["key"], "executions": g["executions"], **dict(zip(columns, row, strict=True))}
                for g in groups
                for row in zip(
                    g["x"], g["mean"], g["std"], g["min"], g["max"], g["count"], strict=True
                )
            ]
        )

    def chart(
        self,
        metric: str,
        *,
        format: Literal["svg", "tex", "csv"] = "svg",
        band: Literal["std", "minmax", "none"] | None = None,
        smooth: float | None = None,
        log_x: bool = False,
        log_y: bool = False,
        title: str | None = None,
        x: XAxis | None = None,
        group_by: Sequence[str] | None = None,
        buckets: int | None = None,
        **filters: Unpack[Filters],
    ) -> bytes:
        """A chart of a metric over the filtered executions: SVG, a standalone pgfplots figure
        (``tex``) or its data as CSV, one line per group with its band."""
        style: dict[str, Any] = {"band": band, "smooth": smooth, "title": title}
        query: Query = [("format", format)]
        query += [(k, _value(v)) for k, v in style.items() if v is not None]
        query += [(k, "true") for k, on in (("log_x", log_x), ("log_y", log_y)) if on]
        query += _aggregation_query(metric, x, group_by, buckets) + _filter_query(filters)
        return self._request("GET", "/api/chart", query=query).content

    def table(
        self,
        *,
        group_by: Sequence[str] | None = None,
        baseline: Mapping[str, Any] | None = None,
        **filters: Unpack[Filters],
    ) -> SummaryTable:
        """The summary table of the filtered executions: final figures per group, seeds
        collapsed, relative to the ``baseline`` group (its settings, ``{"agent.encoder.kind":
        "mlp"}``) where one is named."""
        query = _table_query(group_by, baseline, filters)
        return cast(SummaryTable, self._json("GET", "/api/table", query=query))

    def table_frame(
        self,
        *,
        group_by: Sequence[str] | None = None,
        baseline: Mapping[str, Any] | None = None,
        **filters: Unpack[Filters],
    ) -> pd.DataFrame:
        """:meth:`table` as a DataFrame: one row per group, its settings, ``executions``, and
        per column key ``KEY`` (the mean), ``KEY_std``, ``KEY_n`` and ``KEY_relative``."""
        table = self.table(group_by=group_by, baseline=baseline, **filters)
        rows = []
        for row in table["rows"]:
            flat: dict[str, Any] = {**row["key"], "executions": row["executions"]}
            for column, cell in zip(table["columns"], row["cells"], strict=True):
                key = column["key"]
                flat[key] = cell["mean"]
                flat[f"{key}_std"] = cell["std"]
                flat[f"{key}_n"] = cell["n"]
                flat[f"{key}_relative"] = cell["relative"]
            rows.append(flat)
        return _frame(rows)

    def table_text(
        self,
        format: Literal["tex", "csv"],
        *,
        group_by: Sequence[str] | None = None,
        baseline: Mapping[str, Any] | None = None,
        **filters: Unpack[Filters],
    ) -> str:
        """The summary table as a standalone booktabs LaTeX table (``tex``) or CSV."""
        query = [("format", format), *_table_query(group_by, baseline, filters)]
        return self._request("GET", "/api/table", query=query).text

    # A run's side: what polab.run() calls.

    def create_run(
        self,
        name: str,
        *,
        tags: Sequence[str] = (),
        config: Mapping[str, Any] | None = None,
        seed: int = 0,
    ) -> NewRun:
        """Starts a run outside the queue (``POST /api/runs``, a submitter's token): an
        experiment of one running job, leased to the caller, with its attempt token."""
        body = {"name": name, "tags": list(tags), "config": dict(config or {}), "seed": seed}
        return cast(NewRun, self._json("POST", "/api/runs", body=body))

    def heartbeat(self, job_id: int, attempt: int) -> bool:
        """Renews an attempt's lease; true when the job was cancelled. Raises
        :class:`~polab.errors.Fenced` once the attempt lost its lease."""
        answer = self._json("POST", f"/api/jobs/{job_id}/heartbeat", body={"attempt": attempt})
        return bool(answer["cancel"])

    def upload(
        self,
        job_id: int,
        attempt: int,
        seq: int,
        points: Sequence[Point],
        events: Sequence[Any] = (),
    ) -> bool:
        """Uploads batch ``seq`` of an attempt; false when that batch was stored before."""
        body = {"attempt": attempt, "seq": seq, "points": list(points), "events": list(events)}
        return bool(self._json("POST", f"/api/jobs/{job_id}/batches", body=body)["stored"])

    def finish(self, job_id: int, attempt: int, outcome: Outcome, error: str | None = None) -> Job:
        """Ends an attempt as succeeded, failed (with its error) or cancelled."""
        body = {"attempt": attempt, "outcome": outcome, "error": error}
        return cast(Job, self._json("POST", f"/api/jobs/{job_id}/finish", body=body))


def _raise_for(answer: httpx.Response) -> None:
    """Raises the error of a failed answer (read in full), with the server's message."""
    if not answer.is_error:
        return
    try:
        message = str(answer.json()["error"])
    except (ValueError, KeyError, TypeError):
        message = answer.text or answer.reason_phrase
    raise for_status(answer.status_code, message)


def _file_name(answer: httpx.Response) -> str | None:
    """The file name in the answer's Content-Disposition, if a plain one."""
    found = re.search(r'filename="([^"/\\]+)"', answer.headers.get("content-disposition", ""))
    return found.group(1) if found and found.group(1) not in (".", "..") else None


def verify_sha256(
    expected: str, actual: str, what: str = "the download", status: int | None = None
) -> None:
    """Raises :class:`~polab.errors.Corrupt` unless the SHA-256 ``actual`` (hex) is
    ``expected`` (hex, of either case)."""
    if actual.lower() != expected.strip().lower():
        message = f"{what}: its bytes' SHA-256 is {actual}, the server's is {expected}"
        raise Corrupt(message, status)


def _aggregation_query(
    metric: str, x: XAxis | None, group_by: Sequence[str] | None, buckets: int | None
) -> Query:
    query = [("metric", metric), *_group_by(group_by)]
    query += [(k, str(v)) for k, v in (("x", x), ("buckets", buckets)) if v is not None]
    return query


def _table_query(
    group_by: Sequence[str] | None, baseline: Mapping[str, Any] | None, filters: Filters
) -> Query:
    query = _group_by(group_by)
    query += [(f"baseline.{path}", json.dumps(v)) for path, v in (baseline or {}).items()]
    return query + _filter_query(filters)


__all__ = ["Client", "Filters", "PolabError"]
