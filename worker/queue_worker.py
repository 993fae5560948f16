"""The robot side of the queue: claim a job through the API, run it, report it back.

The worker never touches the database. Its robot's Celery queue hands it a job id; with
the robot's own token it claims the job (the claim returns what to run) and reports
state, progress, log lines, the self-test and the artifacts back through the API::

    Celery message run_job(42)
      -> POST /internal/jobs/42/claim            409: not claimable (redelivered,
                                                      cancelled, elsewhere): ack, nothing
      -> run_repository_job(...)                 fetch, build, episodes, self-test
           observer: state running / self_test, progress (<= 2/s), episode summaries, logs
           should_stop: the heartbeat's cancel_requested for job 42
      -> PUT  /internal/jobs/42/artifacts/NAME   every file of the output, with sha256
      -> POST /internal/robots/self-test         the self-test, when it ran
      -> POST /internal/jobs/42/state            the final state, commit and results

Reports sent while the job runs go through a background thread, so the control loop
never waits for the network. A job that ran is not lost because the server was away: its
end is kept on this PC (``final_report.py``) and retried with backoff until the server
has acknowledged it, by a restarted worker too (docs/job-outcomes.md, "When the API is
down").

A :class:`Heartbeat` thread, started when the Celery worker is ready, registers the robot
and beats every 2 s while the worker is idle or busy; its answers carry the cancel flag.

Configuration: ``TRIFINGER_WORKER_SERVER_URL``, the robot's token in
``TRIFINGER_WORKER_ROBOT_TOKEN`` or in a file only its owner may read named by
``TRIFINGER_WORKER_ROBOT_TOKEN_FILE`` (never on a command line: ``/proc/PID/cmdline`` is
readable by every local user), ``TRIFINGER_WORKER_BACKEND`` (``sim``), and
:class:`WorkerSettings` (``TRIFINGER_WORKER_*``).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import queue
import shutil
import stat
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, cast

from trifinger_cluster.client.http import ApiError, ServerUnreachable
from trifinger_cluster.client.robot_client import ClaimedJob, RobotClient, RobotStatus, StateName
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import get_task

from .backend import RobotBackend
from .control_loop import ClockMode, StepProgress
from .faults import Fault, parse_fault
from .final_report import FinalReport, find_pending
from .job import INFO_FILE, RESULTS_FILE, JobOutcome, JobSpec
from .repository_job import RepositoryJobRequest, run_repository_job
from .self_test import run_self_test
from .settings import WorkerSettings
from .sim_backend import SimRobot

log = logging.getLogger(__name__)

SERVER_URL_ENV = "TRIFINGER_WORKER_SERVER_URL"
ROBOT_TOKEN_ENV = "TRIFINGER_WORKER_ROBOT_TOKEN"
ROBOT_TOKEN_FILE_ENV = "TRIFINGER_WORKER_ROBOT_TOKEN_FILE"
#: a token file larger than this is not a token file
_MAX_TOKEN_FILE_BYTES = 4096
BACKEND_ENV = "TRIFINGER_WORKER_BACKEND"

HEARTBEAT_INTERVAL_S = 2.0
#: Progress reports at most this often (the last step of an episode is always sent).
PROGRESS_INTERVAL_S = 0.5
#: How long a report outside a job (a stale job, a command's answer) is retried.
LIVE_REPORT_PATIENCE_S = 60.0
#: How long the claim is retried while the server is unreachable.
CLAIM_PATIENCE_S = 60.0
#: The longest wait between two tries of a report: short, so that the job goes on soon
#: after the server is back.
REPORT_RETRY_MAX_WAIT_S = 10.0
#: The server takes at most this many log lines a request.
MAX_LOG_LINES = 1000

T = TypeVar("T")


class ConfigurationError(RuntimeError):
    pass


def read_token_file(path: Path) -> str:
    """The robot token in ``path``: a regular file that only its owner may read or write
    (``chmod 600``); surrounding whitespace is dropped."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError as error:
        raise ConfigurationError(
            f"cannot read the robot token file {path}: {error.strerror}"
        ) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ConfigurationError(f"the robot token file {path} is not a regular file")
        if mode & 0o077:
            raise ConfigurationError(
                f"the robot token file {path} is accessible to group or others (mode "
                f"{stat.S_IMODE(mode):04o}); make it readable by its owner only: chmod 600 {path}"
            )
        data = os.read(fd, _MAX_TOKEN_FILE_BYTES + 1)
    finally:
        os.close(fd)
    try:
        token = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        token = ""
    if not token or len(data) > _MAX_TOKEN_FILE_BYTES or any(c.isspace() for c in token):
        raise ConfigurationError(
            f"the robot token file {path} does not hold one token; write only the token that "
            "'trifinger-cluster robots add NAME' printed into it"
        )
    return token


def robot_token_from_env() -> str:
    """The robot token from ``TRIFINGER_WORKER_ROBOT_TOKEN_FILE`` (a file) or
    ``TRIFINGER_WORKER_ROBOT_TOKEN``; "" when neither is set."""
    path = os.environ.get(ROBOT_TOKEN_FILE_ENV, "").strip()
    token = os.environ.get(ROBOT_TOKEN_ENV, "").strip()
    if path and token:
        raise ConfigurationError(
            f"both {ROBOT_TOKEN_ENV} and {ROBOT_TOKEN_FILE_ENV} are set; set only one"
        )
    return read_token_file(Path(path)) if path else token


def _json_safe(value: Any) -> Any:
    """NaN and infinities become None (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _is_transient(error: ApiError) -> bool:
    """Worth trying again: no answer, or the server failed (5xx)."""
    return isinstance(error, ServerUnreachable) or error.status_code >= 500


def _is_lost_job(error: ApiError) -> bool:
    """The server says the job is no longer this robot's to run (reaped, re-queued)."""
    return error.status_code in (404, 409)


def deliver(
    what: str,
    call: Callable[[], T],
    patience_s: float,
    context: str,
    stop: threading.Event | None = None,
) -> T | ApiError:
    """Call ``call``, retrying transient failures with backoff for up to ``patience_s``.

    Returns the call's result, or the last :class:`ApiError` (a refusal at once, or a
    transient failure past the patience).
    """
    deadline = time.monotonic() + patience_s
    wait = 1.0
    while True:
        try:
            return call()
        except ApiError as error:
            if not _is_transient(error) or time.monotonic() + wait > deadline:
                log.warning("event=report_failed what=%s %s error=%r", what, context, str(error))
                return error
            log.info(
                "event=report_retry what=%s %s wait_s=%.0f error=%r",
                what,
                context,
                wait,
                str(error),
            )
            if stop is not None:
                if stop.wait(wait):
                    return error
            else:
                time.sleep(wait)
            wait = min(wait * 2, REPORT_RETRY_MAX_WAIT_S)


# -- the heartbeat -----------------------------------------------------------------------


class Heartbeat:
    """Registers the robot, then beats every ``interval_s`` in a thread; idle or busy.

    ``cancel_requested(job_id)`` is True once a heartbeat answer said the user cancelled
    that job. Start it with :meth:`start`; the constructor starts nothing.
    """

    def __init__(
        self,
        client: RobotClient,
        backend: str = "sim",
        interval_s: float = HEARTBEAT_INTERVAL_S,
        on_registered: Callable[[RobotStatus], None] | None = None,
        on_commands: Callable[[list[dict[str, Any]]], None] | None = None,
    ) -> None:
        self.client = client
        self.backend = backend
        self.interval_s = interval_s
        self.on_registered = on_registered
        #: gets the operator commands of every answer (repeated until acknowledged)
        self.on_commands = on_commands
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._last: RobotStatus | None = None
        self._registered = False
        self._cancelled: set[int] = set()
        self._thread: threading.Thread | None = None

    @property
    def robot_name(self) -> str:
        last = self.last
        return "?" if last is None else last.robot

    @property
    def last(self) -> RobotStatus | None:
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

    def _record(self, status: RobotStatus) -> None:
        with self._lock:
            self._last = status
            if status.job_id is not None and status.cancel_requested:
                if status.job_id not in self._cancelled:
                    log.info("event=cancel_requested job=%s robot=%s", status.job_id, status.robot)
                self._cancelled.add(status.job_id)

    def _call(self, path: str, body: dict[str, Any] | None = None) -> RobotStatus:
        """Register or beat; the answer's ``commands`` go to ``on_commands``."""
        response = self.client.http.request(
            "POST", f"/internal/robots/{path}", json=body, safe_to_retry=True
        )
        document = response.json()
        status = RobotStatus.model_validate(document)
        commands = document.get("commands") if isinstance(document, dict) else None
        if commands and self.on_commands is not None:
            try:
                self.on_commands([c for c in commands if isinstance(c, dict)])
            except Exception:
                log.exception("event=commands_failed robot=%s", status.robot)
        return status

    def _register(self) -> None:
        try:
            status = self._call("register", {"backend": self.backend})
        except ApiError as error:
            log.warning("event=register_failed url=%s error=%r", self.client.base_url, str(error))
            return
        self._registered = True
        self._record(status)
        log.info(
            "event=registered robot=%s state=%s job=%s backend=%s",
            status.robot,
            status.state,
            status.job_id,
            self.backend,
        )
        if self.on_registered is not None:
            try:
                self.on_registered(status)
            except Exception:
                log.exception("event=on_registered_failed robot=%s", status.robot)

    def beat(self) -> RobotStatus | None:
        """One heartbeat now; None when the server did not answer."""
        if not self._registered:
            self._register()
            return self.last if self._registered else None
        try:
            status = self._call("heartbeat")
        except ApiError as error:
            log.warning("event=heartbeat_failed robot=%s error=%r", self.robot_name, str(error))
            return None
        self._record(status)
        return status

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception:  # the heartbeat must outlive any surprise
                log.exception("event=heartbeat_crashed robot=%s", self.robot_name)


# -- reports while the job runs ----------------------------------------------------------


@dataclass(frozen=True)
class _State:
    state: StateName
    message: str


@dataclass(frozen=True)
class _Progress:
    episode: int
    step: int
    episode_length: int
    episode_return: float | None
    summary: dict[str, Any] | None = None


@dataclass(frozen=True)
class _Log:
    line: str


_Item = _State | _Progress | _Log | None


class JobReporter:
    """Sends a running job's reports from a thread, in order: states and episode
    summaries as they come, log lines in batches, step progress coalesced to at most one
    report per ``PROGRESS_INTERVAL_S``.

    ``lost`` turns True when the server says the job is no longer this robot's (404/409
    to a report): the job should stop.

    States and episode summaries are retried for ``patience_s`` (the server must not miss
    a state: it accepts only the moves of the state machine); step progress and log
    lines for ``live_patience_s``, then dropped.
    """

    def __init__(
        self,
        client: RobotClient,
        job_id: int,
        robot: str,
        patience_s: float,
        live_patience_s: float,
    ) -> None:
        self.client = client
        self.job_id = job_id
        self.robot = robot
        self.patience_s = patience_s
        self.live_patience_s = live_patience_s
        #: the live states the job went through that the server has not acknowledged
        self.unsent_states: list[str] = []
        self.lost = False
        self._queue: queue.Queue[_Item] = queue.Queue()
        self._lock = threading.Lock()
        self._latest_step: _Progress | None = None
        self._last_progress_sent = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"trifinger-reporter-{job_id}", daemon=True
        )

    @property
    def context(self) -> str:
        return f"job={self.job_id} robot={self.robot}"

    def start(self) -> None:
        self._thread.start()

    def state(self, state: StateName, message: str) -> None:
        with self._lock:
            self.unsent_states.append(state)
        self._queue.put(_State(state, message))

    def step(self, progress: _Progress) -> None:
        with self._lock:
            self._latest_step = progress

    def episode_end(self, progress: _Progress) -> None:
        with self._lock:
            self._latest_step = None
        self._queue.put(progress)

    def log(self, line: str) -> None:
        self._queue.put(_Log(line))

    def close(self) -> None:
        """Send what is queued (waiting out an outage of the server), then stop."""
        self._queue.put(None)
        self._thread.join(timeout=self.patience_s + 60.0)
        if self._thread.is_alive():
            log.warning("event=reporter_stuck %s", self.context)
            self._stop.set()
            self._thread.join(timeout=10)

    def _run(self) -> None:
        closing = False
        while not closing:
            try:
                item = self._queue.get(timeout=PROGRESS_INTERVAL_S / 2)
            except queue.Empty:
                item = _Log("")  # nothing queued: only the step progress, below
            else:
                if item is None:
                    closing = True
            batch: list[str] = []
            items: list[_Item] = [item]
            while True:  # drain what is queued, keeping the order
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            for entry in items:
                if entry is None:
                    closing = True
                elif isinstance(entry, _Log):
                    if entry.line:
                        batch.append(entry.line)
                else:
                    self._send_logs(batch)
                    batch = []
                    self._send(entry)
            self._send_logs(batch)
            self._send_step(force=closing)

    def _send_logs(self, lines: list[str]) -> None:
        for start in range(0, len(lines), MAX_LOG_LINES):
            chunk = lines[start : start + MAX_LOG_LINES]
            self._call(
                "logs",
                functools.partial(self.client.report_logs, self.job_id, chunk),
                self.live_patience_s,
            )

    def _send_step(self, force: bool) -> None:
        with self._lock:
            latest = self._latest_step
            due = force or time.monotonic() - self._last_progress_sent >= PROGRESS_INTERVAL_S
            if latest is None or not due:
                return
            self._latest_step = None
        self._send(latest)

    def _send(self, entry: _State | _Progress) -> None:
        if isinstance(entry, _State):
            sent = self._call(
                f"state_{entry.state}",
                lambda: self.client.report_state(self.job_id, entry.state, entry.message),
                self.patience_s,
            )
            if sent:
                with self._lock:
                    self.unsent_states.remove(entry.state)
            log.info("event=state job=%s robot=%s state=%s", self.job_id, self.robot, entry.state)
            return
        self._last_progress_sent = time.monotonic()
        self._call(
            "progress",
            lambda: self.client.report_progress(
                self.job_id,
                entry.episode,
                entry.step,
                entry.episode_length,
                entry.episode_return,
                entry.summary,
            ),
            self.live_patience_s if entry.summary is None else self.patience_s,
        )

    def _call(self, what: str, call: Callable[[], None], patience_s: float) -> bool:
        """Deliver one report; True when the server acknowledged it."""
        if self.lost:
            return False
        result = deliver(what, call, patience_s, self.context, self._stop)
        if isinstance(result, ApiError) and _is_lost_job(result):
            log.warning("event=job_lost %s detail=%r", self.context, result.detail)
            self.lost = True
        return not isinstance(result, ApiError)


class ApiObserver:
    """The job runner's observer: passes state changes, progress, episode summaries and
    log lines to a :class:`JobReporter`. Never blocks on the network."""

    #: states the runner announces that the worker reports while the job runs; the
    #: claim already made it ``preparing``, and the final state is reported last
    LIVE_STATES = frozenset({JobStatus.RUNNING, JobStatus.SELF_TEST})

    def __init__(self, reporter: JobReporter, episode_length: int) -> None:
        self.reporter = reporter
        self.episode_length = episode_length

    def on_status(self, status: JobStatus, message: str) -> None:
        self.reporter.log(f"{status.value}: {message}")
        if status in self.LIVE_STATES:
            self.reporter.state(cast(StateName, status.value), message)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.reporter.log(f"episode {episode_index + 1}/{n_episodes} started")
        self.reporter.step(_Progress(episode_index + 1, 0, self.episode_length, 0.0))

    def on_step(self, progress: StepProgress) -> None:
        self.reporter.step(
            _Progress(
                progress.episode_index + 1,
                progress.step,
                progress.episode_length,
                _json_safe(float(progress.episode_return)),
            )
        )

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        index = int(summary.get("episode_index", 0))
        n_steps = int(summary.get("n_steps", 0))
        episode_return = summary.get("return")
        self.reporter.episode_end(
            _Progress(
                index + 1,
                n_steps,
                self.episode_length,
                episode_return if isinstance(episode_return, int | float) else None,
                _json_safe(summary),
            )
        )
        line = (
            f"episode {index + 1} ended ({summary.get('end', 'completed')}): "
            f"{n_steps} steps, return {episode_return}, success {summary.get('success')}"
        )
        if summary.get("message"):
            line += f": {summary['message']}"
        self.reporter.log(line)


# -- operator commands (heartbeat answers) ------------------------------------------------


class CommandHandler:
    """Runs the operator commands that heartbeat answers carry, one at a time, in order,
    in its own thread (so the heartbeat never waits), each id once::

        {"id": 8, "kind": "inject_fault", "fault": "stuck_joint:4"}  kept in this process,
                                              applied to every new simulated robot
        {"id": 9, "kind": "clear_faults"}
        {"id": 7, "kind": "selftest", "robot_id": 3}   the self-test on a fresh robot with
                                              those faults, when no job runs (it waits for
                                              ``robot_lock``), reported with the command id

    Each command is acknowledged (a self-test by its report), after which the server no
    longer sends it; one whose acknowledgement failed runs again from a later answer.
    """

    def __init__(
        self,
        client: RobotClient,
        settings: WorkerSettings,
        robot_lock: threading.Lock,
        robot_factory: Callable[[int, Sequence[Fault]], RobotBackend] | None = None,
    ) -> None:
        self.client = client
        self.settings = settings
        self.robot_lock = robot_lock
        self.robot_factory = robot_factory or _sim_robot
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
        return self._ack(command, {"error": f"unknown command {kind!r}"})

    def _self_test(self, command: dict[str, Any]) -> bool:
        command_id = int(command["id"])
        robot_id = int(command.get("robot_id", 0))
        with self.robot_lock:  # never during a job
            if self.settings.robot_backend == "kinematic":
                passed, summary, checks = True, "kinematic backend: no physics to test", []
            else:
                robot = self.robot_factory(robot_id, self.faults)
                try:
                    report = run_self_test(robot)
                finally:
                    robot.shutdown()
                document = report.to_dict()
                passed, summary = report.passed, str(document["summary"])
                checks = _json_safe(document["checks"])
        log.info("event=self_test command=%s passed=%s %s", command_id, passed, summary)
        result = deliver(
            "self_test",
            lambda: self.client.http.request(
                "POST",
                "/internal/robots/self-test",
                params={"command_id": command_id},
                json={"passed": passed, "summary": summary[:20_000], "checks": checks},
            ),
            LIVE_REPORT_PATIENCE_S,
            f"command={command_id}",
        )
        return not isinstance(result, ApiError)

    def _ack(self, command: dict[str, Any], result: dict[str, Any]) -> bool:
        command_id = int(command["id"])
        answer = deliver(
            "command_ack",
            lambda: self.client.http.request(
                "POST", f"/internal/robots/commands/{command_id}/ack", json={"result": result}
            ),
            LIVE_REPORT_PATIENCE_S,
            f"command={command_id}",
        )
        return not isinstance(answer, ApiError)


def _sim_robot(robot_id: int, faults: Sequence[Fault]) -> RobotBackend:
    robot = SimRobot(robot_id)
    for fault in faults:
        robot.inject_fault(fault)
    return robot


# -- the worker ---------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return document if isinstance(document, dict) else None


class QueueWorker:
    """One robot's worker: its API client, its heartbeat, and the jobs it runs."""

    def __init__(
        self,
        client: RobotClient,
        settings: WorkerSettings,
        backend: str = "sim",
        heartbeat_interval_s: float = HEARTBEAT_INTERVAL_S,
    ) -> None:
        self.client = client
        self.settings = settings
        self.current_job_id: int | None = None
        #: held while a job or an operator's self-test uses the robot
        self.robot_lock = threading.Lock()
        self.commands = CommandHandler(client, settings, self.robot_lock)
        self.heartbeat = Heartbeat(
            client,
            backend,
            heartbeat_interval_s,
            on_registered=self._on_registered,
            on_commands=self.commands.submit,
        )

    @classmethod
    def from_env(cls) -> QueueWorker:
        server_url = os.environ.get(SERVER_URL_ENV, "").strip()
        token = robot_token_from_env()
        if not server_url or not token:
            raise ConfigurationError(
                f"set {SERVER_URL_ENV} (e.g. http://server:8000) and {ROBOT_TOKEN_ENV} (the "
                f"robot's token, from an operator) or {ROBOT_TOKEN_FILE_ENV} (a file holding "
                "it, chmod 600); or pass --server-url and --robot-token-file to "
                "trifinger-worker serve"
            )
        return cls(
            RobotClient(server_url, token),
            WorkerSettings(),
            backend=os.environ.get(BACKEND_ENV, "sim"),
        )

    @property
    def robot(self) -> str:
        return self.heartbeat.robot_name

    def start(self) -> None:
        self.heartbeat.start()

    def stop(self) -> None:
        self.heartbeat.stop()

    def _on_registered(self, status: RobotStatus) -> None:
        """A job the server still counts as ours that this process is not running was
        left by an earlier worker process (crash, kill -9, power loss): it is ours to
        end, as a host error, so that it is retried elsewhere at once."""
        stale = status.job_id
        if stale is None or stale == self.current_job_id:
            return
        pending = find_pending(self.settings.work_dir, stale)
        if pending is not None:
            # it ran to its end here; only the server had not heard it all yet
            job_dir, report = pending
            log.warning("event=final_report_resumed job=%s robot=%s", stale, status.robot)
            threading.Thread(
                target=self._deliver_final,
                args=(report, job_dir),
                name=f"trifinger-final-report-{stale}",
                daemon=True,
            ).start()
            return
        log.warning("event=stale_job job=%s robot=%s", stale, status.robot)
        result = deliver(
            "state_host_error",
            lambda: self.client.report_state(
                stale, "host_error", f"the worker of robot {status.robot} restarted during the job"
            ),
            LIVE_REPORT_PATIENCE_S,
            f"job={stale} robot={status.robot}",
        )
        if not isinstance(result, ApiError):
            log.info("event=stale_job_handed_back job=%s robot=%s", stale, status.robot)

    # -- one job ---------------------------------------------------------------------
    def run_claimed_job(self, job_id: int) -> JobStatus | None:
        """Claim ``job_id`` and run it; None when the claim was refused."""
        if not self.heartbeat.running:
            self.start()
        claim = self._claim(job_id)
        if claim is None:
            return None
        self.current_job_id = job_id
        try:
            with self.robot_lock:  # an operator's self-test in progress ends first
                return self._run(claim)
        finally:
            self.current_job_id = None

    def _claim(self, job_id: int) -> ClaimedJob | None:
        context = f"job={job_id} robot={self.robot}"
        deadline = time.monotonic() + CLAIM_PATIENCE_S
        uncertain = False  # a try whose answer we did not get may have claimed it
        wait = 1.0
        while True:
            try:
                claim = self.client.claim_job(job_id)
            except ApiError as error:
                if error.status_code == 409:
                    if uncertain and self._claimed_by_us(job_id):
                        log.warning("event=claim_answer_lost %s", context)
                        self._report_final_unrun(
                            job_id, "host_error", "the answer to the worker's claim was lost"
                        )
                        return None
                    log.info("event=claim_refused %s detail=%r", context, error.detail)
                    return None
                if not _is_transient(error) or time.monotonic() + wait > deadline:
                    log.error("event=claim_failed %s error=%r", context, str(error))
                    return None
                uncertain = True
                log.info("event=claim_retry %s wait_s=%.0f error=%r", context, wait, str(error))
                time.sleep(wait)
                wait = min(wait * 2, 15.0)
                continue
            log.info(
                "event=claimed job=%s robot=%s attempt=%d task=%s repository=%s ref=%s",
                claim.id,
                self.robot,
                claim.attempt,
                claim.task,
                claim.repository,
                claim.ref,
            )
            return claim

    def _claimed_by_us(self, job_id: int) -> bool:
        status = self.heartbeat.beat()
        return status is not None and status.job_id == job_id

    def _report_final_unrun(self, job_id: int, state: StateName, message: str) -> None:
        deliver(
            f"state_{state}",
            lambda: self.client.report_state(job_id, state, message),
            self.settings.report_patience_s,
            f"job={job_id} robot={self.robot}",
        )

    def job_dir(self, claim: ClaimedJob) -> Path:
        return self.settings.work_dir / f"job-{claim.id}-attempt-{claim.attempt}"

    def _spec(self, claim: ClaimedJob) -> JobSpec:
        return JobSpec(
            task=get_task(claim.task),
            robot_id=claim.robot_id,
            policy_class="",
            n_episodes=claim.n_episodes,
            clock=ClockMode(claim.clock),
            episode_length=claim.episode_length,
            wall_time_s=claim.wall_time_s,
            # faults an operator injected (drills, tests): every new simulated robot
            faults=self.commands.faults,
            info={"job_id": claim.id, "attempt": claim.attempt},
        )

    def _run(self, claim: ClaimedJob) -> JobStatus:
        context = f"job={claim.id} robot={self.robot}"
        job_dir = self.job_dir(claim)
        reporter = JobReporter(
            self.client,
            claim.id,
            self.robot,
            self.settings.report_patience_s,
            self.settings.live_report_patience_s,
        )
        reporter.start()
        started = time.monotonic()
        outcome: JobOutcome | None = None
        try:
            spec = self._spec(claim)
            if job_dir.exists():
                shutil.rmtree(job_dir)
            job_dir.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            observer = ApiObserver(reporter, spec.episode_length or spec.task.episode_length)
            outcome = run_repository_job(
                RepositoryJobRequest(claim.repository, claim.ref, spec),
                job_dir,
                self.settings,
                observer=observer,
                should_stop=lambda: self.heartbeat.cancel_requested(claim.id) or reporter.lost,
            )
            status, message = outcome.status, outcome.message
        except Exception as error:
            log.exception("event=job_crashed %s", context)
            status = JobStatus.HOST_ERROR
            message = f"worker error: {type(error).__name__}: {error}"
            reporter.log(f"{status.value}: {message}")
        log.info(
            "event=job_ran %s status=%s duration_s=%.1f message=%r",
            context,
            status.value,
            time.monotonic() - started,
            message,
        )
        # Kept on this PC before anything of the job's end is sent (the reports still
        # queued may wait for the server): a worker restarted from here on sends it again.
        report = self._final_report(claim, status, message, outcome, reporter.unsent_states)
        self._keep(report, job_dir)
        reporter.close()
        if report.states != reporter.unsent_states:
            report.states = list(reporter.unsent_states)
            self._keep(report, job_dir)
        if reporter.lost:
            log.warning("event=job_not_reported %s reason=lost_to_server", context)
            shutil.rmtree(job_dir, ignore_errors=True)
            return status
        self._deliver_final(report, job_dir)
        return status

    def _keep(self, report: FinalReport, job_dir: Path) -> None:
        context = f"job={report.job_id} robot={self.robot}"
        try:
            report.save(job_dir)
            log.info("event=final_report_kept %s", context)
        except OSError as error:  # a full disk: send it from memory all the same
            log.error("event=final_report_not_kept %s error=%r", context, str(error))

    def _final_report(
        self,
        claim: ClaimedJob,
        status: JobStatus,
        message: str,
        outcome: JobOutcome | None,
        states: list[str],
    ) -> FinalReport:
        report = FinalReport(
            job_id=claim.id,
            attempt=claim.attempt,
            states=list(states),
            state=status.value,
            message=message[:20_000] or None,
            commit=None,
            results=None,
            self_test=None,
            out_dir=None,
        )
        if outcome is None:
            return report
        out_dir = outcome.out_dir
        report.out_dir = str(out_dir)
        info = _read_json(out_dir / INFO_FILE) or {}
        report.commit = info.get("commit") if isinstance(info.get("commit"), str) else None
        document = _read_json(out_dir / RESULTS_FILE) or {}
        aggregate = document.get("aggregate", outcome.report.get("aggregate"))
        report.results = _json_safe(aggregate) if isinstance(aggregate, dict) else None
        self_test = outcome.report.get("self_test")
        if isinstance(self_test, dict):
            report.self_test = {
                "passed": bool(self_test.get("passed")),
                "summary": str(self_test.get("summary", ""))[:20_000],
                "checks": _json_safe(list(self_test.get("checks", []))),
            }
        return report

    def _deliver_final(self, report: FinalReport, job_dir: Path) -> None:
        """Send ``report`` until the server has acknowledged all of it; then the job's
        folder goes. Safe to repeat: uploads replace, the state report is idempotent."""
        context = f"job={report.job_id} robot={self.robot}"
        for state in report.states:
            # The states the job went through, again: the server takes only the moves
            # of its state machine, and one it already has is a no-op. A refusal (it is
            # further on already) is no reason to stop.
            deliver(
                f"state_{state}",
                functools.partial(
                    self.client.report_state, report.job_id, cast(StateName, state), None
                ),
                self.settings.report_patience_s,
                context,
            )
        uploaded_all = True
        if report.out_dir is not None:
            uploaded_all = self._upload_artifacts(report.job_id, report.attempt, report.out_dir)
        self_test = report.self_test
        if self_test is not None and not report.self_test_delivered:
            sent = deliver(
                "self_test",
                lambda: self.client.report_self_test(
                    report.job_id,
                    bool(self_test["passed"]),
                    str(self_test["summary"]),
                    list(self_test["checks"]),
                ),
                self.settings.report_patience_s,
                context,
            )
            if not isinstance(sent, ApiError):
                report.self_test_delivered = True
                self._keep(report, job_dir)
            log.info("event=self_test %s passed=%s", context, self_test["passed"])
        final = cast(StateName, report.state)
        result = deliver(
            f"state_{final}",
            lambda: self.client.report_state(
                report.job_id, final, report.message, report.commit, report.results
            ),
            self.settings.report_patience_s,
            context,
        )
        if isinstance(result, ApiError):
            log.error("event=final_state_lost %s state=%s error=%r", context, final, str(result))
        else:
            log.info("event=job_done %s state=%s commit=%s", context, final, report.commit)
        if uploaded_all and not isinstance(result, ApiError):
            shutil.rmtree(job_dir, ignore_errors=True)
        elif isinstance(result, ApiError) and _is_lost_job(result):
            # the server has moved on (the job was retried elsewhere): nothing to resend
            shutil.rmtree(job_dir, ignore_errors=True)
        else:
            log.warning("event=final_report_kept %s folder=%s", context, job_dir)

    def _upload_artifacts(self, job_id: int, attempt: int, out_dir_name: str) -> bool:
        context = f"job={job_id} robot={self.robot}"
        out_dir = Path(out_dir_name)
        if not out_dir.is_dir():
            return True
        ok = True
        for path in sorted(out_dir.iterdir()):
            if not path.is_file() or path.name.endswith(".tmp") or path.name.startswith("."):
                continue
            result = deliver(
                f"artifact_{path.name}",
                functools.partial(self.client.upload_artifact, job_id, attempt, path),
                self.settings.report_patience_s,
                context,
            )
            if isinstance(result, ApiError):
                ok = False
                log.error(
                    "event=artifact_lost %s name=%s error=%r", context, path.name, str(result)
                )
            else:
                log.info(
                    "event=artifact_uploaded %s name=%s size=%d sha256=%s",
                    context,
                    result.name,
                    result.size,
                    result.sha256,
                )
        return ok


# -- the process's one worker (Celery's task and signals call these) ----------------------

_worker: QueueWorker | None = None
_worker_lock = threading.Lock()


def get_worker() -> QueueWorker:
    global _worker
    with _worker_lock:
        if _worker is None:
            _worker = QueueWorker.from_env()
        return _worker


def start_worker() -> None:
    """At the Celery worker's start: register the robot and start its heartbeat."""
    # one line per heartbeat would drown the job's events
    logging.getLogger("httpx").setLevel(logging.WARNING)
    get_worker().start()


def stop_worker() -> None:
    with _worker_lock:
        worker = _worker
    if worker is not None:
        worker.stop()


def run_claimed_job(job_id: int) -> None:
    """The body of the ``trifinger.run_job`` task."""
    get_worker().run_claimed_job(job_id)
