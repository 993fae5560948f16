"""Wake-ups after a commit: "a job was queued or a robot became free" (the dispatcher runs
a round now instead of at its next poll) and "job N has new events" (its event streams
read them now).

A write session of a :class:`~.db.Database` given to :func:`attach` collects, while it
flushes, what its commit will mean (new ``job_events`` and ``robot_events`` rows), and
publishes it only after the commit succeeded; a rollback drops it. A message carries no
data a reader trusts: it only makes a reader look at the database sooner. So a lost or
forged message costs at most a poll interval or one extra read, and polling stays the
durable path everywhere.

Delivery: subscribers of the same process are called directly (``trifinger-cluster up``
runs the API and the dispatcher as separate processes, tests and benchmarks run them as
threads of one); other processes through one transport, chosen by ``wakeup_transport``:

- ``postgresql``: ``NOTIFY``/``LISTEN`` on the database itself (when it is PostgreSQL);
- ``redis``: pub/sub on the broker (when the broker is Redis);
- ``socket``: Unix datagram sockets registered in a folder beside the SQLite file (the
  embedded default, which has neither);
- ``in-process``: no other process hears it.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import event, make_url
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import ATTEMPT_OVER_STATES, JobStatus

from .db import Database, sqlite_file
from .models import JobEvent, RobotEvent, RobotState
from .settings import ServerSettings

log = logging.getLogger(__name__)

#: run a dispatch round: a job was queued, a robot may be free (message: empty)
DISPATCH = "dispatch"
#: these jobs have new events (message: their ids, comma-separated)
JOB_EVENTS = "job-events"
#: state events after which a dispatch round may assign something
_FREES_OR_QUEUES = frozenset({JobStatus.QUEUED.value, *(s.value for s in ATTEMPT_OVER_STATES)})
_IDLE = RobotState.IDLE.value
#: how long the last unsubscribe waits for the listener's connection to close (each
#: transport's listener looks at its stop at least every second)
_LISTENER_JOIN_S = 5.0
#: a listener thread that lost its transport tries again after this long
_RECONNECT_S = 1.0
_CHANNEL = "trifinger_wakeup"

Callback = Callable[[str], None]
Deliver = Callable[[str, str], None]


class Transport(Protocol):
    def send(self, topic: str, message: str) -> None: ...
    def close(self) -> None:
        """Drop what is kept open for sending (the next send opens it again)."""

    def listen(self, deliver: Deliver, stop: threading.Event) -> None:
        """Blocks, calling ``deliver(topic, message)`` per message, until ``stop``."""


class Wakeups:
    """Publish and subscribe by topic; one per process and transport (:func:`wakeups_for`)."""

    def __init__(self, transport: Transport | None) -> None:
        self.transport = transport
        #: tells this process's own messages apart when the transport echoes them
        self.origin = secrets.token_hex(6)
        self._subscribers: dict[str, list[Callback]] = {}
        self._lock = threading.Lock()
        #: the running listener's stop, and its thread
        self._listener: threading.Event | None = None
        self._listener_thread: threading.Thread | None = None

    def publish(self, topic: str, message: str = "") -> None:
        """Never raises: a wake-up that cannot be sent only leaves it to the polling."""
        self._deliver(topic, message)
        if self.transport is None:
            return
        try:
            self.transport.send(topic, f"{self.origin}|{message}")
        except Exception as error:
            log.debug("event=wakeup_send_failed topic=%s error=%r", topic, error)

    def subscribe(self, topic: str, callback: Callback) -> Callable[[], None]:
        """``callback(message)`` for each message on ``topic`` (from any thread, soon: it
        must not block); returns the unsubscribe. The transport is listened to while
        anybody subscribes."""
        with self._lock:
            self._subscribers.setdefault(topic, []).append(callback)
            if self.transport is not None and self._listener is None:
                stop = threading.Event()
                self._listener = stop
                self._listener_thread = threading.Thread(
                    target=self._listen, args=(stop,), name="wakeup-listener", daemon=True
                )
                self._listener_thread.start()

        def unsubscribe() -> None:
            ended: threading.Thread | None = None
            with self._lock:
                with contextlib.suppress(ValueError):
                    self._subscribers.get(topic, []).remove(callback)
                if self._listener is not None and not any(self._subscribers.values()):
                    self._listener.set()
                    self._listener = None
                    ended, self._listener_thread = self._listener_thread, None
            if ended is not None:
                # the listener's connection is closed when this returns (a database
                # restore refuses to run while any session is connected)
                ended.join(_LISTENER_JOIN_S)

        return unsubscribe

    def close(self) -> None:
        """Close the connection kept for sending; a later publish opens it again. Called
        when a server process (or its dispatcher) shuts down."""
        if self.transport is not None:
            try:
                self.transport.close()
            except Exception as error:
                log.debug("event=wakeup_close_failed error=%r", error)

    def _deliver(self, topic: str, message: str) -> None:
        with self._lock:
            callbacks = list(self._subscribers.get(topic, ()))
        for callback in callbacks:
            try:
                callback(message)
            except Exception:
                log.exception("event=wakeup_callback_failed topic=%s", topic)

    def _remote(self, topic: str, message: str) -> None:
        origin, _, body = message.partition("|")
        if origin != self.origin:  # our own were delivered directly
            self._deliver(topic, body)

    def _listen(self, stop: threading.Event) -> None:
        assert self.transport is not None
        failures = 0
        while not stop.is_set():
            try:
                self.transport.listen(self._remote, stop)
                failures = 0
            except Exception as error:
                failures += 1
                level = logging.WARNING if failures == 1 else logging.DEBUG
                log.log(level, "event=wakeup_listener_lost error=%r", error)
                stop.wait(min(_RECONNECT_S * failures, 30.0))


# -- transports ---------------------------------------------------------------------------


class RedisTransport:
    def __init__(self, url: str) -> None:
        import redis

        self._redis = redis.Redis.from_url(url, socket_connect_timeout=2.0, socket_timeout=2.0)
        self._url = url

    def send(self, topic: str, message: str) -> None:
        self._redis.publish(f"{_CHANNEL}:{topic}", message)

    def close(self) -> None:
        self._redis.close()

    def listen(self, deliver: Deliver, stop: threading.Event) -> None:
        import redis

        # its own connection: a blocking read must not share the publisher's socket
        listener = redis.Redis.from_url(self._url, socket_connect_timeout=2.0)
        pubsub = listener.pubsub(ignore_subscribe_messages=True)
        try:
            pubsub.psubscribe(f"{_CHANNEL}:*")
            while not stop.is_set():
                item = pubsub.get_message(timeout=1.0)
                if item is None:
                    continue
                channel = item["channel"].decode().split(":", 1)[1]
                deliver(channel, item["data"].decode())
        finally:
            pubsub.close()
            listener.close()


class PostgresTransport:
    def __init__(self, url: str) -> None:
        self._conninfo = make_url(url).set(drivername="postgresql").render_as_string(False)
        self._sender: Any = None
        self._lock = threading.Lock()

    def send(self, topic: str, message: str) -> None:
        import psycopg

        with self._lock:
            try:
                if self._sender is None or self._sender.closed:
                    self._sender = psycopg.connect(self._conninfo, autocommit=True)
                self._sender.execute("SELECT pg_notify(%s, %s)", (_CHANNEL, f"{topic}|{message}"))
            except Exception:
                if self._sender is not None:
                    self._sender.close()
                self._sender = None
                raise

    def close(self) -> None:
        with self._lock:
            if self._sender is not None:
                self._sender.close()
            self._sender = None

    def listen(self, deliver: Deliver, stop: threading.Event) -> None:
        import psycopg

        with psycopg.connect(self._conninfo, autocommit=True) as connection:
            connection.execute(f"LISTEN {_CHANNEL}")
            while not stop.is_set():
                for notice in connection.notifies(timeout=1.0):
                    topic, _, message = notice.payload.partition("|")
                    deliver(topic, message)


class SocketTransport:
    """Unix datagram sockets with abstract names (no path length limit, nothing left on
    disk but a registry file per listener in ``folder``)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._sender = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sender.setblocking(False)
        self._prefix = (
            "\0trifinger-wakeup-"
            + hashlib.sha256(str(folder.resolve()).encode()).hexdigest()[:16]
            + "-"
        )

    def send(self, topic: str, message: str) -> None:
        data = f"{topic}|{message}".encode()
        for entry in os.scandir(self.folder) if self.folder.is_dir() else ():
            try:
                self._sender.sendto(data, self._prefix + entry.name)
            except ConnectionRefusedError:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)  # its process is gone
            except OSError:
                pass  # a full queue: that listener is awake anyway

    def close(self) -> None:
        pass  # an unbound datagram socket holds nothing anybody waits for

    def listen(self, deliver: Deliver, stop: threading.Event) -> None:
        self.folder.mkdir(mode=0o700, exist_ok=True)
        name = f"{os.getpid()}-{secrets.token_hex(4)}"
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
            listener.bind(self._prefix + name)
            listener.settimeout(1.0)
            registry = self.folder / name
            registry.touch()
            try:
                while not stop.is_set():
                    try:
                        data = listener.recv(65536)
                    except TimeoutError:
                        if not registry.exists():  # a sender took us for gone
                            registry.touch()
                        continue
                    topic, _, message = data.decode().partition("|")
                    deliver(topic, message)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    registry.unlink()


def transport_for(settings: ServerSettings) -> Transport | None:
    kind = settings.wakeup_transport
    if kind == "auto":
        if settings.database_url.startswith("postgresql"):
            kind = "postgresql"
        elif settings.broker_url.split("://", 1)[0] in {"redis", "rediss"}:
            kind = "redis"
        elif sqlite_file(settings.database_url) is not None:
            kind = "socket"
        else:
            kind = "in-process"
    if kind == "postgresql":
        return PostgresTransport(settings.database_url)
    if kind == "redis":
        return RedisTransport(settings.broker_url)
    if kind == "socket":
        path = sqlite_file(settings.database_url)
        if path is None:
            raise ValueError("wakeup_transport 'socket' needs a SQLite file database")
        return SocketTransport(path.with_name(path.name + ".wakeup"))
    return None


_instances: dict[tuple[str, str, str], Wakeups] = {}
_instances_lock = threading.Lock()


def wakeups_for(settings: ServerSettings) -> Wakeups:
    """This process's wake-ups for these settings (one listener thread per transport)."""
    key = (settings.wakeup_transport, settings.database_url, settings.broker_url)
    with _instances_lock:
        found = _instances.get(key)
        if found is None:
            found = _instances[key] = Wakeups(transport_for(settings))
        return found


# -- after a commit -----------------------------------------------------------------------

_PENDING = "trifinger_wakeups"


def attach(db: Database, wakeups: Wakeups) -> None:
    """Publish what ``db``'s write sessions commit (idempotent per database)."""
    if getattr(db, "wakeups", None) is not None:
        return
    db.wakeups = wakeups  # type: ignore[attr-defined]

    def collect(session: Session, _context: Any) -> None:
        pending: dict[str, Any] = session.info.setdefault(
            _PENDING, {"jobs": set(), "dispatch": False}
        )
        for row in session.new:
            if isinstance(row, JobEvent):
                pending["jobs"].add(row.job_id)
                if row.kind == "state" and row.data.get("to") in _FREES_OR_QUEUES:
                    pending["dispatch"] = True
            elif (
                isinstance(row, RobotEvent) and row.kind == "state" and row.data.get("to") == _IDLE
            ):
                pending["dispatch"] = True

    def publish(session: Session) -> None:
        pending = session.info.pop(_PENDING, None)
        if not pending:
            return
        if pending["dispatch"]:
            wakeups.publish(DISPATCH)
        if pending["jobs"]:
            wakeups.publish(JOB_EVENTS, ",".join(str(j) for j in sorted(pending["jobs"])))

    def drop(session: Session) -> None:
        session.info.pop(_PENDING, None)

    for factory in (db.writer, db.reader):
        event.listen(factory, "after_flush", collect)
        event.listen(factory, "after_commit", publish)
        event.listen(factory, "after_rollback", drop)


def parse_job_ids(message: str) -> list[int]:
    return [int(part) for part in message.split(",") if part.strip().isdigit()]


def wait_for(event_: threading.Event, timeout_s: float, stop: threading.Event) -> bool:
    """Wait for ``event_`` up to ``timeout_s``, checking ``stop`` at least twice a second;
    True if ``event_`` was set."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        if event_.wait(min(0.5, remaining)):
            return True
    return False


__all__ = ["DISPATCH", "JOB_EVENTS", "Wakeups", "attach", "wakeups_for"]
