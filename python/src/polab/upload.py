"""The background side of a run: creates it on the server (outside the queue), uploads its
numbered batches with retries, keeps its lease alive and finishes it. Nothing here ever
raises into the script: a server that is down only delays uploads, and one that refuses
them (a lost lease, a bad token) ends them; the run's directory keeps everything either way.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from .client import Client
from .errors import PolabError, ServerError, Unreachable
from .spool import Spool
from .types import Outcome

log = logging.getLogger("polab")
T = TypeVar("T")

# Retries back off from the first delay to the last, doubling.
FIRST_DELAY = 0.5
LAST_DELAY = 30.0


@dataclass
class Attempt:
    """The job attempt a run writes under, and the token that may write it."""

    server: str
    token: str
    job_id: int
    attempt: int
    execution_id: int
    lease_seconds: float | None = None


@dataclass
class NewRun:
    """What ``POST /api/runs`` needs to start a run outside the queue."""

    server: str
    token: str | None
    body: dict[str, Any]


class GaveUp(Exception):
    """The server refused for good, or the run closed while it was unreachable."""


class Uploader:
    """A thread that sends a run's batches in order, each until the server has it.

    ``start`` is an :class:`Attempt` (queue mode: the worker heartbeats and finishes) or a
    :class:`NewRun` (the run creates its job, heartbeats and finishes it itself).
    """

    def __init__(self, start: Attempt | NewRun, spool: Spool, *, timeout: float = 5.0) -> None:
        self.start = start
        self.spool = spool
        self.timeout = timeout
        self.attempt = start if isinstance(start, Attempt) else None
        self.cancelled = False
        self.pending: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self.closing = threading.Event()
        self.deadline = float("inf")
        # Failures since the server last answered: once the run closes, the second ends it.
        self.failures = 0
        self.done = threading.Event()
        self.outcome: tuple[Outcome, str | None] | None = None
        self.thread = threading.Thread(target=self.work, name="polab-upload", daemon=True)
        self.thread.start()

    def send(self, batch: dict[str, Any]) -> None:
        """Queues a batch (already on disk)."""
        self.pending.put(batch)

    def close(self, outcome: Outcome, error: str | None, wait: float) -> None:
        """Sends what is queued, then (outside the queue) the outcome, for up to ``wait``
        seconds while the server answers: two failures in a row end it."""
        self.outcome = (outcome, error)
        self.deadline = time.monotonic() + max(wait, 0.0)
        self.closing.set()
        self.pending.put(None)
        # A call under way may take its whole timeout.
        self.thread.join(max(wait, 0.0) + self.timeout)

    def client(self, token: str | None) -> Client:
        """A client of the run's server with ``token``."""
        return Client(self.start.server, token, timeout=self.timeout)

    def retry(self, call: Callable[[], T]) -> T:
        """Calls until it answers; refusals other than a server's failure are final."""
        delay = FIRST_DELAY
        while True:
            try:
                answer = call()
            except (Unreachable, ServerError) as e:
                self.failures += 1
                late = self.failures > 1 or time.monotonic() >= self.deadline
                if self.closing.is_set() and late:
                    raise GaveUp(str(e)) from e
                log.debug("polab: %s; retrying in %.1f s", e, delay)
                if self.closing.is_set():
                    time.sleep(FIRST_DELAY)
                else:
                    # close() wakes it early: the server may be back by then.
                    self.closing.wait(delay)
                delay = min(2 * delay, LAST_DELAY)
                continue
            except PolabError as e:
                raise GaveUp(str(e)) from e
            self.failures = 0
            return answer

    def work(self) -> None:
        """The thread: the run's start, its batches in order, its end. A batch that cannot
        be sent stops the uploads; outside the queue the run's lease then runs out."""
        try:
            attempt = self.attempt or self.create()
            with self.client(attempt.token) as client:
                while (batch := self.pending.get()) is not None:
                    self.upload(client, attempt, batch)
                self.done.set()
                if isinstance(self.start, NewRun) and self.outcome is not None:
                    outcome, error = self.outcome
                    job, number = attempt.job_id, attempt.attempt
                    self.retry(lambda: client.finish(job, number, outcome, error))
            self.spool.uploaded(attempt.server, attempt.execution_id)
        except GaveUp as e:
            log.warning("polab: uploads stopped (%s); %s holds the run", e, self.spool.directory)
            if isinstance(self.start, Attempt) and not self.closing.is_set():
                # The attempt no longer holds its job (its worker is gone, or another attempt
                # took over): the script's work would be for nobody, so it is asked to stop.
                log.warning("polab: this attempt lost its job: stopping the script")
                os.kill(os.getpid(), signal.SIGTERM)
        finally:
            self.done.set()

    def upload(self, client: Client, attempt: Attempt, batch: dict[str, Any]) -> None:
        """Sends one batch until the server has it (a resend is stored once)."""
        seq, points, events = batch["seq"], batch["points"], batch["events"]
        self.retry(lambda: client.upload(attempt.job_id, attempt.attempt, seq, points, events))

    def create(self) -> Attempt:
        """Starts the run on the server (``POST /api/runs``) and its heartbeats."""
        assert isinstance(self.start, NewRun)
        body = self.start.body
        with self.client(self.start.token) as client:
            run = self.retry(lambda: client.create_run(**body))
        self.attempt = Attempt(
            server=self.start.server,
            token=run["token"],
            job_id=run["job_id"],
            attempt=run["attempt"],
            execution_id=run["execution_id"],
            lease_seconds=run["lease_seconds"],
        )
        beats = threading.Thread(target=self.beat, args=(self.attempt,), daemon=True)
        beats.start()
        return self.attempt

    def beat(self, attempt: Attempt) -> None:
        """Renews the lease a third of it at a time until the uploads are done."""
        period = (attempt.lease_seconds or 60.0) / 3
        with self.client(attempt.token) as client:
            while not self.done.wait(period):
                try:
                    if client.heartbeat(attempt.job_id, attempt.attempt):
                        self.cancelled = True
                except (Unreachable, ServerError) as e:
                    log.debug("polab: heartbeat: %s", e)
                except PolabError as e:
                    log.warning("polab: the server ended this run's lease (%s)", e)
                    return
