"""Operator commands that heartbeat answers carry, run one at a time in their own thread.

::

    {"id": 8, "kind": "inject_fault", "fault": "stuck_joint:4"}  kept in this process,
                                          applied to every new simulated robot
    {"id": 9, "kind": "clear_faults"}
    {"id": 7, "kind": "selftest", "robot_id": 3}   the self-test on a fresh robot with
                                          those faults, when no job runs (it waits for
                                          ``robot_lock``), reported with the command id
    {"id": 10, "kind": "render_videos", "job_id": 42, "attempt": 1}
                                          an old job's videos, asked for by its user: its
                                          log downloaded into the video spool

Each command is acknowledged (a self-test by its report), after which the server no
longer sends it; one whose acknowledgement failed runs again from a later answer.
"""

from __future__ import annotations

import functools
import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import RobotBackendName

from .backend import RobotBackend
from .delivery import deliver
from .faults import Fault, parse_fault
from .job_types import EPISODES_FILE
from .results import json_safe
from .self_test import run_self_test
from .settings import WorkerSettings
from .sim_backend import SimRobot
from .video_spool import SpoolFull, VideoSpool

log = logging.getLogger(__name__)

#: What a kinematic robot's self-test reports: there is nothing physical to test, so it
#: cannot fail, and it says it was skipped rather than that anything passed.
KINEMATIC_SELF_TEST = "skipped: the kinematic backend has no physics to test"

RobotFactory = Callable[[int, Sequence[Fault]], RobotBackend]


def sim_robot(robot_id: int, faults: Sequence[Fault]) -> RobotBackend:
    robot = SimRobot(robot_id)
    for fault in faults:
        robot.inject_fault(fault)
    return robot


class CommandHandler:
    """Runs the operator commands (module docstring) in order, each id once, in its own
    thread, so that the heartbeat never waits for one."""

    def __init__(
        self,
        client: RobotClient,
        settings: WorkerSettings,
        robot_lock: threading.Lock,
        robot_factory: RobotFactory = sim_robot,
        videos: VideoSpool | None = None,
    ) -> None:
        self.client = client
        self.videos = videos
        self.settings = settings
        self.robot_lock = robot_lock
        self.robot_factory = robot_factory
        self._faults: list[Fault] = []
        self._lock = threading.Lock()
        self._seen: set[int] = set()
        self._queue: queue.Queue[dict[str, Any]] = queue.Queue()
        self._thread: threading.Thread | None = None

    @property
    def faults(self) -> tuple[Fault, ...]:
        with self._lock:
            return tuple(self._faults)

    def submit(self, commands: list[dict[str, Any]]) -> None:
        """From the heartbeat thread: queue the commands not seen yet."""
        with self._lock:
            for command in commands:
                command_id = command.get("id")
                if not isinstance(command_id, int) or command_id in self._seen:
                    continue
                self._seen.add(command_id)
                self._queue.put(command)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._run, name="trifinger-commands", daemon=True
                )
                self._thread.start()

    @property
    def pending(self) -> bool:
        """Whether a command waits or runs (an operator's self-test wants the robot
        between two jobs: the worker claims no job ahead meanwhile)."""
        return self._queue.unfinished_tasks > 0

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Tests: True once every queued command ran."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._queue.unfinished_tasks == 0:
                return True
            time.sleep(0.05)
        return False

    def _run(self) -> None:
        while True:
            try:
                command = self._queue.get(timeout=30)
            except queue.Empty:
                return
            try:
                done = self.handle(command)
            except Exception as error:
                log.exception("event=command_crashed command=%s", command.get("id"))
                done = self._ack(command, {"error": f"{type(error).__name__}: {error}"})
            finally:
                self._queue.task_done()
            if not done:
                with self._lock:
                    self._seen.discard(int(command["id"]))

    def handle(self, command: dict[str, Any]) -> bool:
        """Run one command; True when it was acknowledged (or reported)."""
        kind = command.get("kind")
        command_id = int(command["id"])
        log.info("event=command command=%s kind=%s", command_id, kind)
        if kind == "inject_fault":
            try:
                fault = parse_fault(str(command.get("fault", "")))
            except ValueError as error:
                return self._ack(command, {"error": str(error)})
            with self._lock:
                self._faults.append(fault)
            log.warning("event=fault_injected command=%s fault=%r", command_id, fault)
            return self._ack(command, {"faults": [repr(f) for f in self.faults]})
        if kind == "clear_faults":
            with self._lock:
                self._faults.clear()
            log.info("event=faults_cleared command=%s", command_id)
            return self._ack(command, {"faults": []})
        if kind == "selftest":
            return self._self_test(command)
        if kind == "render_videos":
            return self._render_videos(command)
        return self._ack(command, {"error": f"unknown command {kind!r}"})

    def _self_test(self, command: dict[str, Any]) -> bool:
        command_id = int(command["id"])
        robot_id = int(command.get("robot_id", 0))
        with self.robot_lock:  # never during a job
            if self.settings.robot_backend == RobotBackendName.KINEMATIC:
                passed, summary, checks = True, KINEMATIC_SELF_TEST, []
            else:
                robot = self.robot_factory(robot_id, self.faults)
                try:
                    report = run_self_test(robot)
                finally:
                    robot.shutdown()
                document = report.to_dict()
                passed, summary = report.passed, str(document["summary"])
                checks = json_safe(document["checks"])
        log.info("event=self_test command=%s passed=%s %s", command_id, passed, summary)
        result = deliver(
            "self_test",
            functools.partial(
                self.client.report_self_test,
                passed,
                summary[:20_000],
                checks,
                command_id=command_id,
            ),
            self.settings.control_report_patience_s,
            f"command={command_id}",
        )
        return not isinstance(result, ApiError)

    def _render_videos(self, command: dict[str, Any]) -> bool:
        """An old job's log into the video spool: rendered, uploaded and reported as a
        job's own videos are."""
        job_id, attempt = int(command["job_id"]), int(command["attempt"])
        if self.videos is None or not self.settings.render_videos:
            return self._no_videos(
                command, "this robot renders no videos (its worker's render_videos setting)"
            )
        try:
            self.videos.check_room()  # the log is not even downloaded without room
        except SpoolFull as full:
            return self._no_videos(command, str(full))
        folder = self.settings.work_dir / f"render-{job_id}-attempt-{attempt}"
        folder.mkdir(parents=True, exist_ok=True)
        try:
            downloaded = deliver(
                "download_log",
                functools.partial(
                    self.client.download_artifact,
                    job_id,
                    attempt,
                    EPISODES_FILE,
                    folder / EPISODES_FILE,
                ),
                self.settings.control_report_patience_s,
                f"job={job_id} command={command['id']}",
            )
            if isinstance(downloaded, ApiError):
                self.videos.report_unavailable(
                    job_id, attempt, f"the robot could not download the log: {downloaded}"
                )
                return self._ack(command, {"error": str(downloaded)})
            try:
                order = self.videos.take(job_id, attempt, downloaded)
            except SpoolFull as full:
                return self._no_videos(command, str(full))
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        if order is None:
            return self._ack(command, {"error": "the log could not be kept for rendering"})
        self.videos.release(order)
        return self._ack(command, {"spooled": True})

    def _no_videos(self, command: dict[str, Any], why: str) -> bool:
        """The command's job gets no videos from this robot: said to the job, then acked."""
        if self.videos is not None:
            self.videos.report_unavailable(int(command["job_id"]), int(command["attempt"]), why)
        return self._ack(command, {"error": why})

    def _ack(self, command: dict[str, Any], result: dict[str, Any]) -> bool:
        command_id = int(command["id"])
        answer = deliver(
            "command_ack",
            functools.partial(self.client.ack_command, command_id, result),
            self.settings.control_report_patience_s,
            f"command={command_id}",
        )
        return not isinstance(answer, ApiError)
