"""Whether an API process is there to hear the robots, and since when.

Robots show they are alive by calling the API; the dispatcher's reaper, which runs
without the API, takes a robot whose heartbeats stopped for ``heartbeat_timeout_s`` as
lost and hands its job back as a host error. When the API itself is down, every robot
falls silent at once, through no fault of its own, and the job it is running would be
thrown away (and run a second time) for an outage of the server.

So every API process records here, from a thread, that it is serving. The reaper counts
a robot's silence only over time some API process was serving without a break
(:func:`serving_since`): no API, no blame; an API back after an outage first gives every
robot a full ``heartbeat_timeout_s`` to be heard again.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from .db import Database
from .models import ApiInstance, utcnow
from .settings import ServerSettings

log = logging.getLogger(__name__)

#: An API process beats at most this often...
MAX_BEAT_INTERVAL_S = 2.0
#: ...and at least this many times within a robot's heartbeat timeout, so that an API
#: outage is seen before any robot could be blamed for its silence.
BEATS_PER_HEARTBEAT_TIMEOUT = 6
#: Missing this many beats in a row counts as a break in serving.
MISSED_BEATS_FOR_A_BREAK = 3
#: Rows of API processes gone this long are deleted.
FORGET_AFTER = timedelta(days=1)


def beat_interval_s(settings: ServerSettings) -> float:
    return min(MAX_BEAT_INTERVAL_S, settings.heartbeat_timeout_s / BEATS_PER_HEARTBEAT_TIMEOUT)


def break_after_s(settings: ServerSettings) -> float:
    """Silence of an API process longer than this is a break in its serving."""
    return MISSED_BEATS_FOR_A_BREAK * beat_interval_s(settings)


def beat(session: Session, instance: str, settings: ServerSettings) -> None:
    """Record that API process ``instance`` serves now; after a break, a new stretch."""
    now = utcnow()
    row = session.get(ApiInstance, instance)
    if row is None:
        session.add(
            ApiInstance(
                id=instance,
                host=socket.gethostname()[:255],
                pid=os.getpid(),
                started_at=now,
                available_since=now,
                last_seen_at=now,
            )
        )
        return
    if (now - row.last_seen_at).total_seconds() > break_after_s(settings):
        row.available_since = now
    row.last_seen_at = now


def serving_since(session: Session, settings: ServerSettings) -> datetime | None:
    """Since when some API process has served without a break; None when none serves."""
    fresh = utcnow() - timedelta(seconds=break_after_s(settings))
    # min() keeps the column's type, so the value comes back timezone-aware
    since: datetime | None = session.scalar(
        select(func.min(ApiInstance.available_since)).where(ApiInstance.last_seen_at >= fresh)
    )
    return since


def instance_serving(session: Session, instance: str, settings: ServerSettings) -> bool:
    """Whether the API process ``instance`` still beats."""
    fresh = utcnow() - timedelta(seconds=break_after_s(settings))
    seen = session.scalar(select(ApiInstance.last_seen_at).where(ApiInstance.id == instance))
    return seen is not None and seen >= fresh


class ApiLiveness:
    """The API process's beat thread. :meth:`start` beats once before it returns."""

    def __init__(self, db: Database, settings: ServerSettings) -> None:
        self.db = db
        self.settings = settings
        self.instance = secrets.token_hex(8)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Beat once now, then from the thread. A database that cannot take the beat
        does not stop the API from starting (``/readyz`` says what is wrong with it)."""
        try:
            self._beat()
            with self.db.write() as session:
                session.execute(
                    delete(ApiInstance).where(ApiInstance.last_seen_at < utcnow() - FORGET_AFTER)
                )
        except Exception:
            log.exception("event=api_liveness_beat_failed instance=%s", self.instance)
        self._thread = threading.Thread(
            target=self._run, name="trifinger-api-liveness", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """A stopped API hears no robot either: its row goes."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        try:
            with self.db.write() as session:
                session.execute(delete(ApiInstance).where(ApiInstance.id == self.instance))
        except Exception:
            log.exception("event=api_liveness_stop_failed instance=%s", self.instance)

    def _beat(self) -> None:
        with self.db.write() as session:
            beat(session, self.instance, self.settings)

    def _run(self) -> None:
        while not self._stop.wait(beat_interval_s(self.settings)):
            try:
                self._beat()
            except Exception:  # a database hiccup is a break in serving, not the end
                log.exception("event=api_liveness_beat_failed instance=%s", self.instance)
