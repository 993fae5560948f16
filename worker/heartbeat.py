"""The robot's heartbeat: registers the robot, then beats in a thread, idle or busy.

Each beat is one request, never retried (the next beat is the retry), that waits at
most ``heartbeat_timeout_s`` for each of its phases, so a server that is slow or does
not answer at all never holds the heartbeat past ``WorkerSettings.heartbeat_bound_s``,
which is below the server's own heartbeat timeout. The answer carries the cancel flag
of the robot's job and the operators' commands.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import httpx

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.robot_api import HeartbeatAnswer

from .delivery import server_answered

log = logging.getLogger(__name__)


class Heartbeat:
    """Registers the robot, then beats every ``interval_s`` in a thread.

    ``cancel_requested(job_id)`` is True once an answer said the user cancelled that
    job. Start it with :meth:`start`; the constructor starts nothing.
    """

    def __init__(
        self,
        client: RobotClient,
        backend: str,
        interval_s: float,
        timeout_s: float,
        on_registered: Callable[[HeartbeatAnswer], None] | None = None,
        on_commands: Callable[[list[dict[str, Any]]], None] | None = None,
        on_answer: Callable[[HeartbeatAnswer], None] | None = None,
    ) -> None:
        self.client = client
        self.backend = backend
        self.interval_s = interval_s
        self.timeout = httpx.Timeout(timeout_s)
        self.on_registered = on_registered
        #: gets the operator commands of every answer (repeated until acknowledged)
        self.on_commands = on_commands
        #: gets every answer after the registration's (which goes to ``on_registered``)
        self.on_answer = on_answer
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._last: HeartbeatAnswer | None = None
        self._registered = False
        self._cancelled: set[int] = set()
        self._thread: threading.Thread | None = None

    @property
    def robot_name(self) -> str:
        last = self.last
        return "?" if last is None else last.robot

    @property
    def last(self) -> HeartbeatAnswer | None:
        with self._lock:
            return self._last

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Register once now (so the robot shows up at once), then beat in a thread."""
        if self.running:
            return
        self._stop.clear()
        self._register()
        self._thread = threading.Thread(target=self._run, name="trifinger-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    def cancel_requested(self, job_id: int) -> bool:
        with self._lock:
            return job_id in self._cancelled

    def beat(self) -> HeartbeatAnswer | None:
        """One heartbeat now (a registration until one succeeded); None when the
        server did not answer."""
        if not self._registered:
            self._register()
            return self.last if self._registered else None
        try:
            answer = self.client.heartbeat(timeout=self.timeout)
        except ApiError as error:
            log.warning("event=heartbeat_failed robot=%s error=%r", self.robot_name, str(error))
            return None
        server_answered()
        self._record(answer)
        if self.on_answer is not None:
            try:
                self.on_answer(answer)
            except Exception:
                log.exception("event=on_answer_failed robot=%s", answer.robot)
        return answer

    def _register(self) -> None:
        try:
            answer = self.client.register(self.backend, timeout=self.timeout)
        except ApiError as error:
            log.warning("event=register_failed url=%s error=%r", self.client.base_url, str(error))
            return
        self._registered = True
        server_answered()
        self._record(answer)
        log.info(
            "event=registered robot=%s state=%s job=%s backend=%s",
            answer.robot,
            answer.state,
            answer.job_id,
            self.backend,
        )
        if self.on_registered is not None:
            try:
                self.on_registered(answer)
            except Exception:
                log.exception("event=on_registered_failed robot=%s", answer.robot)

    def _record(self, answer: HeartbeatAnswer) -> None:
        with self._lock:
            self._last = answer
            for job_id, cancelled in (
                (answer.job_id, answer.cancel_requested),
                (answer.next_job_id, answer.next_cancel_requested),
            ):
                if job_id is not None and cancelled:
                    if job_id not in self._cancelled:
                        log.info("event=cancel_requested job=%s robot=%s", job_id, answer.robot)
                    self._cancelled.add(job_id)
        if answer.commands and self.on_commands is not None:
            try:
                self.on_commands(list(answer.commands))
            except Exception:
                log.exception("event=commands_failed robot=%s", answer.robot)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception:  # the heartbeat must outlive any surprise
                log.exception("event=heartbeat_crashed robot=%s", self.robot_name)
