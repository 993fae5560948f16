"""A running job's reports to the server, sent from a thread so that the control loop
never waits for the network.

:class:`ApiObserver` is the job runner's observer; it hands states, step progress,
episode summaries and log lines to a :class:`JobReporter`, which sends them in order
under the worker's retry policy (``delivery.py``).
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import LogReport

from .control_loop import StepProgress
from .delivery import deliver, is_lost_job
from .results import json_safe

log = logging.getLogger(__name__)

#: Progress reports at most this often (the last step of an episode is always sent).
PROGRESS_INTERVAL_S = 0.5
#: The server takes at most this many log lines a request (the contract's bound).
MAX_LOG_LINES: int = next(
    bound.max_length
    for bound in LogReport.model_fields["lines"].metadata
    if isinstance(getattr(bound, "max_length", None), int)
)


@dataclass(frozen=True)
class _State:
    state: JobStatus
    message: str


@dataclass(frozen=True)
class Progress:
    episode: int
    step: int
    episode_length: int
    episode_return: float | None
    summary: dict[str, Any] | None = None


@dataclass(frozen=True)
class _Log:
    line: str


_Item = _State | Progress | _Log | None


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
        self.lost = False
        #: the live states the job went through that the server has not acknowledged
        self._unsent_states: list[JobStatus] = []
        self._queue: queue.Queue[_Item] = queue.Queue()
        self._lock = threading.Lock()
        self._latest_step: Progress | None = None
        self._last_progress_sent = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"trifinger-reporter-{job_id}", daemon=True
        )

    @property
    def context(self) -> str:
        return f"job={self.job_id} robot={self.robot}"

    @property
    def unsent_states(self) -> tuple[JobStatus, ...]:
        with self._lock:
            return tuple(self._unsent_states)

    def start(self) -> None:
        self._thread.start()

    def state(self, state: JobStatus, message: str) -> None:
        with self._lock:
            self._unsent_states.append(state)
        self._queue.put(_State(state, message))

    def step(self, progress: Progress) -> None:
        with self._lock:
            self._latest_step = progress

    def episode_end(self, progress: Progress) -> None:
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
            items: list[_Item] = [item]
            while True:  # drain what is queued, keeping the order
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            batch: list[str] = []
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

    def _send(self, entry: _State | Progress) -> None:
        if isinstance(entry, _State):
            sent = self._call(
                f"state_{entry.state.value}",
                functools.partial(
                    self.client.report_state, self.job_id, entry.state, entry.message
                ),
                self.patience_s,
            )
            if sent:
                with self._lock:
                    self._unsent_states.remove(entry.state)
            log.info("event=state job=%s robot=%s state=%s", self.job_id, self.robot, entry.state)
            return
        self._last_progress_sent = time.monotonic()
        self._call(
            "progress",
            functools.partial(
                self.client.report_progress,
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
        if isinstance(result, ApiError) and is_lost_job(result):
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
            self.reporter.state(status, message)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.reporter.log(f"episode {episode_index + 1}/{n_episodes} started")
        self.reporter.step(Progress(episode_index + 1, 0, self.episode_length, 0.0))

    def on_step(self, progress: StepProgress) -> None:
        self.reporter.step(
            Progress(
                progress.episode_index + 1,
                progress.step,
                progress.episode_length,
                json_safe(float(progress.episode_return)),
            )
        )

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        index = int(summary.get("episode_index", 0))
        n_steps = int(summary.get("n_steps", 0))
        episode_return = summary.get("return")
        self.reporter.episode_end(
            Progress(
                index + 1,
                n_steps,
                self.episode_length,
                episode_return if isinstance(episode_return, int | float) else None,
                json_safe(summary),
            )
        )
        line = (
            f"episode {index + 1} ended ({summary.get('end', 'completed')}): "
            f"{n_steps} steps, return {episode_return}, success {summary.get('success')}"
        )
        if summary.get("message"):
            line += f": {summary['message']}"
        self.reporter.log(line)
