"""The shapes of the server's answers (crates/api/src/lib.rs), as typed dictionaries."""

from __future__ import annotations

from typing import Any, Literal, NotRequired, TypedDict

ExecutionState = Literal["running", "succeeded", "failed", "lost", "released", "cancelled"]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Outcome = Literal["succeeded", "failed", "cancelled"]
ArtifactKind = Literal["checkpoint", "policy"]


class JobCounts(TypedDict):
    """How many jobs of an experiment are in each state."""

    queued: int
    running: int
    succeeded: int
    failed: int
    cancelled: int


class Experiment(TypedDict):
    """An experiment and how far its jobs have come."""

    id: int
    name: str
    tags: list[str]
    created_at: int
    spec: dict[str, Any]
    jobs: JobCounts


class Job(TypedDict):
    """One job: a grid point and seed of an experiment."""

    id: int
    experiment_id: int
    state: JobState
    attempt: int
    params: dict[str, Any]
    env: str
    encoder: str
    seed: int
    error: str | None


class Execution(TypedDict):
    """One execution: an attempt at a job. Times are Unix milliseconds."""

    id: int
    job_id: int
    experiment_id: int
    attempt: int
    state: ExecutionState
    worker: str
    version: str
    image: str | None
    env: str
    encoder: str
    seed: int
    params: dict[str, Any]
    started_at: int
    ended_at: int | None
    error: str | None
    metrics: NotRequired[dict[str, float | None]]
    """The figures of the list's ``columns``, by spec (absent without ``columns``)."""


class SeriesInfo(TypedDict):
    """A series' name and length."""

    name: str
    points: int


class ExecutionDetail(Execution):
    """An execution with its resolved configuration and its series."""

    config: dict[str, Any]
    series: list[SeriesInfo]


class Page(TypedDict):
    """A page of executions and how many match the filter in all pages."""

    total: int
    items: list[Execution]


class Series(TypedDict):
    """One metric series of an execution, column by column."""

    name: str
    idx: list[int]
    step: list[int]
    wall_time: list[float]
    value: list[float]


class RunEvent(TypedDict):
    """A stored run event and the batch it came in."""

    seq: int
    body: Any


class GroupSeries(TypedDict):
    """One group's series aggregated over its executions per x."""

    key: dict[str, Any]
    executions: int
    x: list[float]
    mean: list[float]
    std: list[float]
    min: list[float]
    max: list[float]
    count: list[int]


class Column(TypedDict):
    """A column of a summary table."""

    key: str
    label: str


class Cell(TypedDict):
    """A group's figure in one column: mean, sample std, count, relative to the baseline (%)."""

    mean: float | None
    std: float | None
    n: int
    relative: float | None


class Row(TypedDict):
    """One group of a summary table."""

    key: dict[str, Any]
    executions: int
    baseline: bool
    cells: list[Cell]


class SummaryTable(TypedDict):
    """Final figures per group of executions, seeds collapsed."""

    group_by: list[str]
    columns: list[Column]
    rows: list[Row]


class NewRun(TypedDict):
    """The answer to ``POST /api/runs``: the run's ids, its lease and its attempt token."""

    experiment_id: int
    job_id: int
    execution_id: int
    attempt: int
    lease_seconds: float
    token: str


class Artifact(TypedDict):
    """A checkpoint or a policy of a job, kept in the server's object store
    (crates/api/src/artifacts.rs). ``created_at`` is Unix milliseconds."""

    id: int
    job_id: int
    execution_id: int
    """The execution (attempt) that uploaded it."""
    attempt: int
    kind: ArtifactKind
    """A checkpoint is the whole state a job resumes from; a policy is the actor and the
    configuration that rebuilds it (``config.json`` and ``actor.bpk``)."""
    step: int
    """The environment step the run had reached."""
    size: int
    sha256: str
    """The SHA-256 of its bytes, hex."""
    created_at: int


class Point(TypedDict):
    """One metric value as uploaded."""

    name: str
    idx: int
    step: int
    wall_time: float
    value: float
