"""One watcher per API process for all job event streams: a stream subscribes to its job
and sleeps until that job has new events, instead of polling the database itself.

The hub learns of new events two ways: a wake-up after a commit (server/wakeup.py: this
process's own commits at once, other processes' through the wake-up transport), and,
as the durable path for a lost wake-up, one poll of the newest event id every
``poll_s`` while any stream is open (one indexed query per process, not one per stream).
A woken stream reads its events from the database itself, from its own last id, so the
order, the ``Last-Event-ID`` resumption and who may see what stay the stream's.

Streams live on event loops, the hub's poller on a thread of its own: a wake is handed
to the stream's loop with ``call_soon_threadsafe``, so it works with any number of loops
(uvicorn has one, a test client one per request).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Awaitable, Callable
from types import TracebackType
from typing import Any, TypeVar

from sqlalchemy import func, select

from . import wakeup
from .db import Database
from .models import JobEvent

log = logging.getLogger(__name__)

#: how often the hub looks for events nobody announced (committed by a process the
#: wake-up transport does not reach, or announced by a lost message)
POLL_S = 0.25
_Read = TypeVar("_Read")


class Subscription:
    """A stream's place in the hub: ``await wait(timeout)`` until its job has news."""

    def __init__(self, hub: JobEventHub, job_id: int) -> None:
        self.hub = hub
        self.job_id = job_id
        self.loop = asyncio.get_running_loop()
        self.news = asyncio.Event()

    def wake(self) -> None:
        self.loop.call_soon_threadsafe(self.news.set)

    async def wait(self, timeout_s: float) -> bool:
        """True when there is news (then cleared), False after ``timeout_s`` without."""
        try:
            await asyncio.wait_for(self.news.wait(), timeout_s)
        except TimeoutError:
            return False
        self.news.clear()
        return True

    def __enter__(self) -> Subscription:
        self.hub._add(self)
        return self

    def __exit__(
        self, _type: type[BaseException] | None, _e: BaseException | None, _t: TracebackType | None
    ) -> None:
        self.hub._remove(self)


class JobEventHub:
    def __init__(
        self, db: Database, wakeups: wakeup.Wakeups | None, poll_s: float = POLL_S
    ) -> None:
        self.db = db
        self.poll_s = poll_s
        self._by_job: dict[int, set[Subscription]] = {}
        self._lock = threading.Lock()
        self._poller: threading.Thread | None = None
        self._has_streams = threading.Condition(self._lock)
        self._wakeups = wakeups
        #: job id -> how many times it was woken (a read keyed by it is fresh enough)
        self._generation: dict[int, int] = {}
        #: reads in flight, by (loop, job, after id, generation)
        self._reads: dict[tuple[int, int, int, int], asyncio.Future[Any]] = {}
        #: listening to the wake-ups while any stream is open
        self._unsubscribe: Callable[[], None] | None = None

    async def read_shared(
        self, job_id: int, after_id: int, read: Callable[[], Awaitable[_Read]]
    ) -> _Read:
        """``await read()``, or the result of the same read another stream of this loop
        has in flight: the streams of one job, woken together, read the database once.
        Shared only among reads started since the job's latest wake-up, so a stream never
        gets a read older than the news that woke it."""
        with self._lock:
            generation = self._generation.get(job_id, 0)
        key = (id(asyncio.get_running_loop()), job_id, after_id, generation)
        future = self._reads.get(key)
        if future is None:
            future = asyncio.ensure_future(read())
            self._reads[key] = future
            future.add_done_callback(lambda _done: self._reads.pop(key, None))
        result: _Read = await asyncio.shield(future)
        return result

    def subscribe(self, job_id: int) -> Subscription:
        """``with hub.subscribe(job_id) as subscription:`` (inside the stream's loop);
        subscribe before the first read, so no event falls between the read and the wait."""
        return Subscription(self, job_id)

    def _add(self, subscription: Subscription) -> None:
        with self._lock:
            self._by_job.setdefault(subscription.job_id, set()).add(subscription)
            if self._poller is None:
                self._poller = threading.Thread(
                    target=self._poll, name="job-event-hub", daemon=True
                )
                self._poller.start()
            if self._wakeups is not None and self._unsubscribe is None:
                self._unsubscribe = self._wakeups.subscribe(wakeup.JOB_EVENTS, self._announced)
            self._has_streams.notify()

    def _remove(self, subscription: Subscription) -> None:
        with self._lock:
            streams = self._by_job.get(subscription.job_id)
            if streams is not None:
                streams.discard(subscription)
                if not streams:
                    del self._by_job[subscription.job_id]
                    self._generation.pop(subscription.job_id, None)
            if not self._by_job and self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None

    def streams(self) -> int:
        with self._lock:
            return sum(len(s) for s in self._by_job.values())

    def wake(self, job_ids: list[int]) -> None:
        with self._lock:
            for job_id in job_ids:
                self._generation[job_id] = self._generation.get(job_id, 0) + 1
            woken = [s for j in job_ids for s in self._by_job.get(j, ())]
        for subscription in woken:
            try:
                subscription.wake()
            except RuntimeError:  # its loop is closed: the stream is gone
                self._remove(subscription)

    def _announced(self, message: str) -> None:
        self.wake(wakeup.parse_job_ids(message))

    def _poll(self) -> None:
        newest: int | None = None
        while True:
            with self._lock:
                while not self._by_job:
                    newest = None  # nobody listens: pick up from "now" next time
                    self._has_streams.wait()
            try:
                newest = self._poll_once(newest)
            except Exception as error:
                log.warning("event=job_event_poll_failed error=%r", error)
            time.sleep(self.poll_s)

    def _poll_once(self, newest: int | None) -> int | None:
        with self.db.read() as session:
            if newest is None:
                return session.scalar(select(func.max(JobEvent.id))) or 0
            rows = session.execute(
                select(JobEvent.job_id, func.max(JobEvent.id))
                .where(JobEvent.id > newest)
                .group_by(JobEvent.job_id)
            ).all()
        if not rows:
            return newest
        self.wake([job_id for job_id, _ in rows])
        return max(newest, *(int(top) for _, top in rows))
