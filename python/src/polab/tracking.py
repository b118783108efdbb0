"""A run: what a training script records, summarised per epoch as polab's agent does, spooled
to a directory and streamed to the server in the background.

Outside the queue, ``polab.run(server=...)`` starts its own run on the server (``POST
/api/runs``), keeps its lease and finishes it. Started by a worker (``POLAB_JOB_ID`` set), it
takes the server, token, job, config and seed from the environment, uploads only, and turns
SIGTERM into :class:`Terminated` so that ``with`` blocks unwind and flush.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import statistics
import sys
import threading
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from .spool import Spool
from .types import Outcome, Point
from .upload import Attempt, NewRun, Uploader

# A batch is cut at an epoch's end, at this many points, or this many seconds after the last.
BATCH_POINTS = 5000
BATCH_SECONDS = 5.0


class Terminated(SystemExit):
    """SIGTERM reached a script run by a worker: the worker stops it (a cancel, its own stop)."""

    def __init__(self) -> None:
        super().__init__(128 + signal.SIGTERM)


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over``'s values in, tables merged key by key."""
    merged = dict(base)
    for key, value in over.items():
        old = merged.get(key)
        if isinstance(old, Mapping) and isinstance(value, Mapping):
            merged[key] = _merge(old, value)
        else:
            merged[key] = value
    return merged


def _job_config() -> dict[str, Any] | None:
    """The configuration of the job that started this script; none outside the queue."""
    if "POLAB_JOB_ID" not in os.environ:
        return None
    text = os.environ.get("POLAB_CONFIG")
    if text is None:
        text = Path(os.environ["POLAB_CONFIG_FILE"]).read_text(encoding="utf-8")
    config = json.loads(text)
    if not isinstance(config, dict):
        raise ValueError("POLAB_CONFIG must be a JSON object")
    return config


def config(defaults: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The script's hyperparameters: ``defaults`` with the queued job's configuration merged in
    (table by table) when a worker started the script, ``defaults`` alone otherwise."""
    return _merge(defaults or {}, _job_config() or {})


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: {value} is not a finite number")
    return value


@dataclass
class _Episodes:
    """The episodes of one phase of an epoch: return, cost and custom values of each."""

    returns: list[float] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=dict)


@dataclass
class _Due:
    """An epoch whose training steps are done; it is summarised once its test episodes are."""

    step: int
    cumulative_return: float
    cumulative_cost: float
    steps_per_second: float


class Run:
    """A run, recording into ``directory`` and (given a server) streaming there.

    Make one with :func:`polab.run`. Use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        *,
        name: str,
        config: dict[str, Any],
        tags: Sequence[str],
        seed: int,
        directory: Path,
        epoch_steps: int,
        start: Attempt | NewRun | None,
        close_timeout: float,
    ) -> None:
        if epoch_steps < 1:
            raise ValueError("epoch_steps must be at least 1")
        self.name = name
        self.config = config
        self.tags = list(tags)
        self.seed = seed
        self.epoch_steps = epoch_steps
        self.close_timeout = close_timeout
        run = {"name": name, "tags": self.tags, "config": config, "seed": seed}
        self.spool = Spool(directory, run)
        self.started = time.monotonic()
        self.steps = 0
        self.cumulative_return = 0.0
        self.cumulative_cost = 0.0
        self.closed = False
        self._lock = threading.RLock()
        self._testing = False
        self._epoch = 0
        self._epoch_start = (0, self.started)
        self._due: _Due | None = None
        self._train = _Episodes()
        self._test = _Episodes()
        self._last_test = _Episodes()
        self._pending: dict[bool, dict[str, float]] = {False: {}, True: {}}
        self._logged: dict[str, int] = {}
        self._points: list[Point] = []
        self._events: list[Any] = [{"event": "started", "name": name, "step": 0}]
        self._seq = 0
        self._flushed = self.started
        self._uploader = Uploader(start, self.spool) if start is not None else None
        self._signal: Any = None
        if isinstance(start, Attempt) and threading.current_thread() is threading.main_thread():
            self._signal = signal.signal(signal.SIGTERM, self._terminate)

    @property
    def directory(self) -> Path:
        """The run's directory: ``polab upload DIR`` sends it to a server later."""
        return self.spool.directory

    @property
    def execution_id(self) -> int | None:
        """The execution on the server, once it is known."""
        attempt = self._uploader.attempt if self._uploader else None
        return attempt.execution_id if attempt else None

    @property
    def cancelled(self) -> bool:
        """Whether the run's experiment was cancelled on the server (a run outside the queue
        then ends as cancelled); a script may check it to stop early."""
        return self._uploader is not None and self._uploader.cancelled

    def _terminate(self, signum: int, frame: FrameType | None) -> None:
        raise Terminated()

    def _wall(self) -> float:
        return time.monotonic() - self.started

    def _point(self, name: str, idx: int, step: int, value: float) -> None:
        self._points.append(
            {"name": name, "idx": idx, "step": step, "wall_time": self._wall(), "value": value}
        )

    # What the wrapper (or a loop of one's own) reports.

    @contextmanager
    def testing(self) -> Iterator[None]:
        """Episodes that end inside are test episodes; their steps are not training steps."""
        with self._lock:
            was, self._testing = self._testing, True
        try:
            yield
        finally:
            self._testing = was

    def _open(self) -> None:
        if self.closed:
            raise RuntimeError(f"the run {self.name!r} is closed: it records nothing more")

    def step(self, reward: float, cost: float = 0.0) -> None:
        """Counts one environment step (a training step unless :meth:`testing`)."""
        if self._testing:
            return
        reward, cost = _finite("reward", reward), _finite("cost", cost)
        with self._lock:
            self._open()
            if self._due is not None:
                self._end_epoch()
            self.steps += 1
            self.cumulative_return += reward
            self.cumulative_cost += cost
            if self.steps - self._epoch_start[0] >= self.epoch_steps:
                self._due = self._cut()
            self._maybe_flush()

    def episode(self, ret: float, cost: float, length: int) -> None:
        """Records an episode that ended (a test episode inside :meth:`testing`); the values
        of :meth:`log_episode` since the last one go with it."""
        ret, cost = _finite("return", ret), _finite("cost", cost)
        with self._lock:
            self._open()
            episodes = self._test if self._testing else self._train
            episodes.returns.append(ret)
            episodes.costs.append(cost)
            values = self._pending[self._testing]
            self._pending[self._testing] = {}
            for key, value in values.items():
                episodes.values.setdefault(key, []).append(value)
            if not self._testing:
                # A training episode is known by the step it ended at, as polab's agent does.
                for key, value in {"return": ret, "cost": cost, "length": length, **values}.items():
                    self._point(f"episode/{key}", self.steps, self.steps, float(value))
            self._maybe_flush()

    # Custom values.

    def log_episode(self, key: str, value: float) -> None:
        """A custom value of the episode under way: stored as ``episode/KEY`` per training
        episode, and per epoch as the mean ``train/KEY`` and ``test/KEY``."""
        if key in ("return", "cost", "length"):
            raise ValueError(f"episode/{key} is the wrapper's own: name the value otherwise")
        with self._lock:
            self._pending[self._testing][key] = _finite(key, value)

    def log(self, name: str, value: float, step: int | None = None) -> None:
        """A custom value: once per run without ``step`` (stored at index 0), or a series over
        ``step`` (indexed by the order of the calls)."""
        value = _finite(name, value)
        with self._lock:
            self._open()
            idx = self._logged.get(name, 0)
            if step is None and idx > 0:
                raise ValueError(f"{name} is logged once per run: give a step to log a series")
            self._logged[name] = idx + 1
            self._point(name, idx, self.steps if step is None else step, value)
            self._maybe_flush()

    def event(self, body: Any) -> None:
        """A run event of one's own (any JSON value), stored as sent."""
        with self._lock:
            self._events.append(body)

    # Epochs, batches and the end.

    def _summary(self, prefix: str, episodes: _Episodes, idx: int, step: int) -> None:
        if episodes.returns:
            self._point(f"{prefix}/return", idx, step, statistics.fmean(episodes.returns))
            self._point(f"{prefix}/cost", idx, step, statistics.fmean(episodes.costs))
        for key, values in episodes.values.items():
            self._point(f"{prefix}/{key}", idx, step, statistics.fmean(values))

    def _spread(self, prefix: str, episodes: _Episodes, idx: int, step: int) -> None:
        for key, values in (("return", episodes.returns), ("cost", episodes.costs)):
            # The sample standard deviation (n - 1), 0 for one value, as polab's agent has it.
            std = statistics.stdev(values) if len(values) > 1 else 0.0
            self._point(f"{prefix}/{key}_std", idx, step, std)

    def _cut(self) -> _Due:
        """The epoch's training as it stands: its last step, R, Z and speed."""
        start_step, start_time = self._epoch_start
        seconds = max(time.monotonic() - start_time, 1e-9)
        speed = (self.steps - start_step) / seconds
        return _Due(self.steps, self.cumulative_return, self.cumulative_cost, speed)

    def _end_epoch(self) -> None:
        """Summarises the epoch: its training episodes, the test episodes run after its
        training steps, R and Z at its end, and its speed."""
        due = self._due or self._cut()
        idx, step = self._epoch, due.step
        self._summary("train", self._train, idx, step)
        self._summary("test", self._test, idx, step)
        if self._test.returns:
            self._spread("test", self._test, idx, step)
        self._point("cumulative/return", idx, step, due.cumulative_return)
        self._point("cumulative/cost", idx, step, due.cumulative_cost)
        self._point("steps_per_second", idx, step, due.steps_per_second)
        self._last_test = self._test
        self._train, self._test, self._due = _Episodes(), _Episodes(), None
        self._epoch += 1
        self._epoch_start = (self.steps, time.monotonic())
        self._flush()

    def _maybe_flush(self) -> None:
        if len(self._points) >= BATCH_POINTS or time.monotonic() - self._flushed >= BATCH_SECONDS:
            self._flush()

    def _flush(self) -> None:
        """Cuts a batch: to disk first, then to the uploader."""
        if not self._points and not self._events:
            return
        batch = self.spool.batch(self._seq, self._points, self._events)
        self._seq += 1
        self._points, self._events = [], []
        self._flushed = time.monotonic()
        if self._uploader is not None:
            self._uploader.send(batch)

    def close(self, error: BaseException | None = None) -> None:
        """Ends the run: the last epoch, the final figures, its outcome (succeeded; failed with
        ``error``'s text; cancelled after Ctrl-C, SIGTERM in the queue or a cancel), and waits
        a little for the uploads (``close_timeout`` seconds while the server answers)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._testing = False
            if self._due is not None or self.steps > self._epoch_start[0] or self._test.returns:
                self._end_epoch()
            if self._last_test.returns:
                self._summary("final/test", self._last_test, 0, self.steps)
                self._spread("final/test", self._last_test, 0, self.steps)
            self._point("final/cumulative/return", 0, self.steps, self.cumulative_return)
            self._point("final/cumulative/cost", 0, self.steps, self.cumulative_cost)
            self._point("final/wall_time", 0, self.steps, self._wall())
            outcome, message = self._outcome(error)
            self._events.append({"event": "finished", "step": self.steps, "outcome": outcome})
            self._flush()
            self.spool.end(outcome, message)
            if self._signal is not None:
                # The worker kills the script after its grace period: let the uploads finish.
                signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if self._uploader is not None:
            self._uploader.close(outcome, message, self.close_timeout)
        if self._signal is not None:
            signal.signal(signal.SIGTERM, self._signal)

    def _outcome(self, error: BaseException | None) -> tuple[Outcome, str | None]:
        stopped = isinstance(error, (KeyboardInterrupt, Terminated))
        if stopped or (error is None and self.cancelled):
            return "cancelled", None
        if error is None or (isinstance(error, SystemExit) and error.code in (0, None)):
            return "succeeded", None
        return "failed", "".join(traceback.format_exception_only(type(error), error)).strip()

    def __enter__(self) -> Run:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close(error)


def _fresh(parent: Path, stem: str) -> Path:
    path, n = parent / stem, 1
    while path.exists():
        n += 1
        path = parent / f"{stem}-{n}"
    return path


def run(
    name: str | None = None,
    *,
    config: Mapping[str, Any] | None = None,
    tags: Sequence[str] = (),
    seed: int | None = None,
    server: str | None = None,
    token: str | None = None,
    epoch_steps: int = 1000,
    directory: str | os.PathLike[str] | None = None,
    close_timeout: float = 10.0,
) -> Run:
    """Starts a run.

    Outside the queue it records into ``directory`` (a new folder under ``./polab-runs`` when
    absent) and, given a ``server`` and a submitter's ``token``, streams there as an execution
    of a new experiment ``name`` with these ``config``, ``tags`` and ``seed``. Started by a
    worker (``POLAB_JOB_ID`` set), the job's configuration is merged into ``config``, and the
    server, token, seed and directory (under ``POLAB_WORK_DIR``) come from the environment.

    An epoch is ``epoch_steps`` training steps. The server being down never stops the run:
    its directory holds everything, for ``polab upload DIR``.
    """
    name = name or Path(sys.argv[0]).stem or "python"
    settings = dict(config or {})
    job = _job_config()
    start: Attempt | NewRun | None
    if job is not None:
        env = os.environ
        settings = _merge(settings, job)
        seed = int(env.get("POLAB_SEED", settings.get("seed", 0)))
        attempt = int(env["POLAB_ATTEMPT"])
        start = Attempt(
            server=env["POLAB_SERVER"],
            token=env["POLAB_TOKEN"],
            job_id=int(env["POLAB_JOB_ID"]),
            attempt=attempt,
            execution_id=int(env["POLAB_EXECUTION_ID"]),
        )
        parent = Path(env.get("POLAB_WORK_DIR", "."))
        path = Path(directory) if directory else _fresh(parent, f"polab-run-{attempt}")
    else:
        seed = 0 if seed is None else seed
        body = {"name": name, "tags": list(tags), "config": settings, "seed": seed}
        start = NewRun(server, token, body) if server else None
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        slug = re.sub(r"[^\w.-]+", "-", name)
        path = Path(directory) if directory else _fresh(Path("polab-runs"), f"{stamp}-{slug}")
    return Run(
        name=name,
        config=settings,
        tags=tags,
        seed=seed,
        directory=path,
        epoch_steps=epoch_steps,
        start=start,
        close_timeout=close_timeout,
    )
