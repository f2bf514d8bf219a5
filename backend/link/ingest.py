"""The link worker's one database writer for telemetry (group commit): every link's frames are
stored by one thread, as many jobs per transaction as are waiting — one fsync for all, and no
two links contending for SQLite's single write lock.

A database that is busy (SQLite's write lock held by the API process or another program, a
PostgreSQL connection lost) does not fail a job: the batch is retried with a growing pause
until it commits, so the robots' frames queue (their acks wait; the controllers' journals keep
every sample) and no link is dropped mid-session. While the backlog is older than
``ADMIT_BACKLOG_S`` new links are refused at their hello (close code 1013, "try again later"),
so a full database turns robots away at connect rather than dropping one that is running.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from typing import Any, Final, Protocol, TypeVar

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from backend.link.live import RateLimitedLog

logger = logging.getLogger(__name__)


THREAD_DRAIN_S: Final = 10.0
"""How long closing the writer waits for the jobs still queued."""
RETRY_MIN_S: Final = 0.05
RETRY_MAX_S: Final = 1.0
ADMIT_BACKLOG_S: Final = 2.0
"""New links are refused while the oldest waiting telemetry has waited longer than this."""

T = TypeVar("T")
R_co = TypeVar("R_co", covariant=True)
_Item = tuple["GroupJob[Any]", Future[Any], float]
"""A job, its answer, and when it was submitted (monotonic s)."""
_busy_log = RateLimitedLog(10.0)


class GroupJob(Protocol[R_co]):
    """Database work that can share a transaction with other jobs (see GroupCommitWriter)."""

    def store(self, db: Session) -> Any:
        """Write (flush, never commit); refusals are returned as values, not raised."""
        ...

    def answer(self, db: Session, stored: Any) -> R_co:
        """After the commit: what the submitter gets."""
        ...

    def alone(self) -> R_co:
        """The same work in transactions of its own (after the shared one failed)."""
        ...


# A job's class may also define ``prepare_batch(db, jobs)`` (a static method): called once per
# shared transaction with that class's jobs before any of them stores, to read in one query
# what each would otherwise read by itself.


class GroupCommitWriter:
    """One thread that stores every link's telemetry, as many jobs per transaction as are
    waiting (group commit): one fsync for all of them, and no two links contending for
    SQLite's single write lock. Jobs are submitted from any thread or loop and answered
    through a ``concurrent.futures.Future``; a failed shared transaction is retried job by job,
    and one the database could not take (``OperationalError``: locked, busy, full, gone) is
    retried as it is until it commits (see the module text).
    """

    def __init__(self, session_factory: sessionmaker[Session], *, max_jobs: int = 32) -> None:
        self.session_factory = session_factory
        self.max_jobs = max_jobs
        self._queue: queue.SimpleQueue[_Item | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._oldest_s: float | None = None
        self.transactions = 0
        self.jobs = 0
        self.busy_retries = 0

    def submit(self, job: GroupJob[T]) -> Future[T]:
        future: Future[T] = Future()
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._run, name="link-group-commit", daemon=True
                )
                self._thread.start()
            self._queue.put((job, future, time.monotonic()))
        return future

    def backlog_s(self) -> float:
        """How long the oldest telemetry being stored has waited (0 when idle)."""
        oldest = self._oldest_s
        return 0.0 if oldest is None else max(0.0, time.monotonic() - oldest)

    def admits_new_links(self) -> bool:
        """Whether the database keeps up well enough to take another robot."""
        return self.backlog_s() <= ADMIT_BACKLOG_S

    def close(self, timeout_s: float = THREAD_DRAIN_S) -> None:
        """Finish the jobs submitted so far, then stop the thread."""
        with self._lock:
            thread, self._thread = self._thread, None
            if thread is None:
                return
            self._queue.put(None)
        thread.join(timeout_s)
        self._closing.set()  # a batch still waiting for the database gives up now

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.max_jobs:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                batch.append(item)
            self._oldest_s = batch[0][2]
            try:
                self._store(batch)
            finally:
                self._oldest_s = None
            if stop:
                return

    def _store(self, batch: list[_Item]) -> None:
        self.transactions += 1
        self.jobs += len(batch)
        pause_s = RETRY_MIN_S
        while True:
            try:
                answers = self._shared(batch)
            except OperationalError as exc:
                if self._closing.is_set():
                    for _job, future, _at in batch:
                        future.set_exception(exc)
                    return
                self.busy_retries += 1
                _busy_log.warning(
                    "busy", "the database cannot take telemetry now (%s): %s job(s) wait, "
                    "retrying", _first_line(exc), len(batch),
                )  # fmt: skip
                time.sleep(pause_s)
                pause_s = min(RETRY_MAX_S, pause_s * 2)
                continue
            except Exception as exc:
                logger.info("a shared transaction of %s job(s) failed (%s): retrying one by one",
                            len(batch), type(exc).__name__)  # fmt: skip
                for job, future, _at in batch:
                    try:
                        future.set_result(job.alone())
                    except Exception as error:
                        future.set_exception(error)
                return
            break
        for (_job, future, _at), answer in zip(batch, answers, strict=True):
            future.set_result(answer)

    def _shared(self, batch: list[_Item]) -> list[Any]:
        with self.session_factory() as db:
            kinds: dict[type, list[GroupJob[Any]]] = {}
            for job, _future, _at in batch:
                kinds.setdefault(type(job), []).append(job)
            for kind, jobs in kinds.items():
                prepare = getattr(kind, "prepare_batch", None)
                if prepare is not None:
                    prepare(db, jobs)
            stored = [job.store(db) for job, _future, _at in batch]
            db.commit()
            return [
                job.answer(db, item) for (job, _f, _at), item in zip(batch, stored, strict=True)
            ]


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
