"""One robot's worker: its API client, its heartbeat, its operator commands, and the jobs
it claims, runs and reports.

::

    run_claimed_job(42)
      -> claim (claims.py)                       409: not claimable (redelivered,
                                                      cancelled, elsewhere): nothing
      -> run_repository_job(...)                 fetch, build, episodes, self-test
           observer: state running / self_test, progress, episode summaries, logs
                     (reporting.py, from a thread: the control loop never waits)
           should_stop: the heartbeat's cancel flag for job 42, or the job lost
      -> the final report, kept on this PC, then sent (final_report.py, job_end.py)
    meanwhile, from the first episode on: the prefetch of the jobs expected next
    (prefetch.py), so that they start from the build cache

Robot time between jobs is logged with wall-clock timestamps (``t=`` seconds since the
epoch), so that an idle gap can be measured from the logs of one robot:
``event=job_first_progress`` (the first progress report of the job's first episode, at
its step 50 at the latest: an upper bound of its first action) and ``event=job_end_sent``
(the final report, report.json included, acknowledged by the server).

A job that ran is not lost because the server was away: its end is kept on this PC and
retried until the server has acknowledged it, by a restarted worker too
(docs/job-outcomes.md, "When the API is down").
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import ClockMode, JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import HeartbeatAnswer, JobClaimed
from trifinger_cluster.policy_interface.tasks import get_task

from .claims import claim_job
from .commands import CommandHandler
from .control_loop import StepProgress
from .delivery import deliver
from .final_report import FinalReport, find_pending
from .heartbeat import Heartbeat
from .job_end import JobEndSender
from .job_types import JobObserver, JobOrder, JobOutcome
from .prefetch import Prefetcher
from .reporting import ApiObserver, JobReporter
from .repository_job import RepositoryJobRequest, run_repository_job
from .robot_token import ConfigurationError
from .settings import WorkerSettings

log = logging.getLogger(__name__)


class _RobotTimeObserver:
    """Forwards to the job's observer; logs when the job's robot time starts (its first
    progress) and starts the prefetch once the first episode runs (the job's own
    start-up, which needs the CPU, is over by then)."""

    def __init__(
        self, inner: JobObserver, context: str, on_first_episode: Callable[[], None]
    ) -> None:
        self.inner = inner
        self.context = context
        self.on_first_episode = on_first_episode
        self.episode_started = False
        self.progressed = False

    def on_status(self, status: JobStatus, message: str) -> None:
        self.inner.on_status(status, message)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.inner.on_episode_start(episode_index, n_episodes)
        if not self.episode_started:
            self.episode_started = True
            self.on_first_episode()

    def on_step(self, progress: StepProgress) -> None:
        if not self.progressed:
            self.progressed = True
            log.info(
                "event=job_first_progress %s step=%d t=%.3f",
                self.context,
                progress.step,
                time.time(),
            )
        self.inner.on_step(progress)

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        self.inner.on_episode_end(summary)


class RobotWorker:
    """One robot's worker. :meth:`start` registers the robot and starts its heartbeat;
    :meth:`run_claimed_job` runs one job the broker handed over."""

    def __init__(self, client: RobotClient, settings: WorkerSettings) -> None:
        self.client = client
        self.settings = settings
        self.current_job_id: int | None = None
        #: held while a job or an operator's self-test uses the robot
        self.robot_lock = threading.Lock()
        self.commands = CommandHandler(client, settings, self.robot_lock)
        self.heartbeat = Heartbeat(
            client,
            settings.backend,
            settings.heartbeat_interval_s,
            settings.heartbeat_timeout_s,
            on_registered=self._on_registered,
            on_commands=self.commands.submit,
        )
        self.prefetcher = Prefetcher(client, settings, lambda: self.robot)

    @classmethod
    def create(cls, settings: WorkerSettings) -> RobotWorker:
        """The worker of ``settings.server_url`` with the robot's token; raises
        :class:`~.robot_token.ConfigurationError` when either is missing."""
        token = settings.token()
        if not settings.server_url:
            raise ConfigurationError(
                "set TRIFINGER_WORKER_SERVER_URL (e.g. http://server:8000) or pass "
                "--server-url to trifinger-worker serve"
            )
        return cls(RobotClient(settings.server_url, token.get_secret_value()), settings)

    @property
    def robot(self) -> str:
        return self.heartbeat.robot_name

    @property
    def job_end(self) -> JobEndSender:
        return JobEndSender(self.client, self.robot, self.settings.report_patience_s)

    def start(self) -> None:
        self.heartbeat.start()

    def stop(self) -> None:
        self.heartbeat.stop()

    def _on_registered(self, answer: HeartbeatAnswer) -> None:
        """A job the server still counts as ours that this process is not running was
        left by an earlier worker process (crash, kill -9, power loss): it is ours to
        end, as a host error, so that it is retried elsewhere at once -- unless it ran
        to its end here and only the server had not heard it all yet."""
        stale = answer.job_id
        if stale is None or stale == self.current_job_id:
            return
        pending = find_pending(self.settings.work_dir, stale)
        if pending is not None:
            job_dir, report = pending
            log.warning("event=final_report_resumed job=%s robot=%s", stale, answer.robot)
            threading.Thread(
                target=self.job_end.send,
                args=(report, job_dir),
                name=f"trifinger-final-report-{stale}",
                daemon=True,
            ).start()
            return
        log.warning("event=stale_job job=%s robot=%s", stale, answer.robot)
        result = deliver(
            "state_host_error",
            functools.partial(
                self.client.report_state,
                stale,
                JobStatus.HOST_ERROR,
                f"the worker of robot {answer.robot} restarted during the job",
            ),
            self.settings.control_report_patience_s,
            f"job={stale} robot={answer.robot}",
        )
        if not isinstance(result, ApiError):
            log.info("event=stale_job_handed_back job=%s robot=%s", stale, answer.robot)

    # -- one job ---------------------------------------------------------------------
    def run_claimed_job(self, job_id: int) -> JobStatus | None:
        """Claim ``job_id`` and run it; None when the claim was refused."""
        if not self.heartbeat.running:
            self.start()
        claim = claim_job(
            self.client,
            job_id,
            self.robot,
            self.settings.claim_patience_s,
            self._server_job,
            self.settings.report_patience_s,
        )
        if claim is None:
            return None
        # a prefetch building this very job finishes first: the job then starts from it
        self.prefetcher.wait_for(job_id, self.settings.build_timeout_s)
        self.current_job_id = job_id
        try:
            with self.robot_lock:  # an operator's self-test in progress ends first
                return self._run(claim)
        finally:
            self.current_job_id = None

    def _server_job(self) -> int | None:
        """The job the server counts as this robot's, from a heartbeat now."""
        answer = self.heartbeat.beat()
        return None if answer is None else answer.job_id

    def job_dir(self, claim: JobClaimed) -> Path:
        return self.settings.work_dir / f"job-{claim.id}-attempt-{claim.attempt}"

    def _order(self, claim: JobClaimed) -> JobOrder:
        return JobOrder(
            task=get_task(claim.task),
            robot_id=claim.robot_id,
            n_episodes=claim.n_episodes,
            clock=ClockMode(claim.clock),
            episode_length=claim.episode_length,
            wall_time_s=claim.wall_time_s,
            # faults an operator injected (drills, tests): every new simulated robot
            faults=self.commands.faults,
            info={"job_id": claim.id, "attempt": claim.attempt},
        )

    def _run(self, claim: JobClaimed) -> JobStatus:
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
            order = self._order(claim)
            if job_dir.exists():
                shutil.rmtree(job_dir)
            job_dir.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            observer = _RobotTimeObserver(
                ApiObserver(reporter, order.episode_length or order.task.episode_length),
                context,
                functools.partial(self.prefetcher.kick, claim.id),
            )
            outcome = run_repository_job(
                RepositoryJobRequest(claim.repository, claim.ref, order),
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
        job_end = self.job_end
        report = FinalReport.of_outcome(
            claim.id, claim.attempt, status, message, outcome, reporter.unsent_states
        )
        job_end.keep(report, job_dir)
        reporter.close()
        unsent = [str(state) for state in reporter.unsent_states]
        if report.states != unsent:
            report = dataclasses.replace(report, states=unsent)
            job_end.keep(report, job_dir)
        if reporter.lost:
            log.warning("event=job_not_reported %s reason=lost_to_server", context)
            shutil.rmtree(job_dir, ignore_errors=True)
            return status
        job_end.send(report, job_dir)
        log.info("event=job_end_sent %s t=%.3f", context, time.time())
        return status
