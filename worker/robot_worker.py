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
import os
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

from .claim_ahead import JobAhead, claims_during_last_episode
from .claims import claim_job
from .commands import CommandHandler
from .control_loop import StepProgress
from .delivery import deliver
from .final_report import FinalReport, find_pending
from .heartbeat import Heartbeat
from .job_end import JobEndSender
from .job_types import EPISODES_FILE, JobObserver, JobOrder, JobOutcome
from .prefetch import Prefetcher
from .reporting import ApiObserver, JobReporter
from .repository_job import RepositoryJobRequest, run_repository_job
from .robot_token import ConfigurationError
from .settings import WorkerSettings
from .video_spool import SpoolFull, VideoOrder, VideoSpool

log = logging.getLogger(__name__)

#: why a job claimed ahead ended when the server never confirmed its hand-over
_NOT_HANDED_OVER = "the worker could not confirm that the robot was handed over to the job"


class _RobotTimeObserver:
    """Forwards to the job's observer; logs when the job's robot time starts (its first
    progress), starts the prefetch once the first episode runs (the job's own start-up,
    which needs the CPU, is over by then) and the claim of the next job when the job
    nears its end (``claim_ahead.claims_during_last_episode``)."""

    def __init__(
        self,
        inner: JobObserver,
        context: str,
        on_first_episode: Callable[[], None],
        on_nearing_end: Callable[[], None],
        claim_during_last_episode: bool,
    ) -> None:
        self.inner = inner
        self.context = context
        self.on_first_episode = on_first_episode
        self.on_nearing_end = on_nearing_end
        self.claim_during_last_episode = claim_during_last_episode
        self.episode_started = False
        self.progressed = False
        self.n_episodes = 0
        self.episodes_ended = 0
        self.in_last_episode = False
        self.claimed_in_last_episode = False

    def on_status(self, status: JobStatus, message: str) -> None:
        self.inner.on_status(status, message)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.inner.on_episode_start(episode_index, n_episodes)
        self.n_episodes = n_episodes
        if not self.episode_started:
            self.episode_started = True
            self.on_first_episode()
        self.in_last_episode = episode_index == n_episodes - 1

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
        if (
            self.claim_during_last_episode
            and self.in_last_episode
            and not self.claimed_in_last_episode
        ):
            # past the episode's first steps: the policy's warm-up has had the CPU
            self.claimed_in_last_episode = True
            self.on_nearing_end()

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        self.inner.on_episode_end(summary)
        self.episodes_ended += 1
        if self.episodes_ended == self.n_episodes:
            # again on the fast clock: a job queued during the last episode
            self.on_nearing_end()


class RobotWorker:
    """One robot's worker. :meth:`start` registers the robot and starts its heartbeat;
    :meth:`run_claimed_job` runs one job the broker handed over."""

    def __init__(self, client: RobotClient, settings: WorkerSettings) -> None:
        self.client = client
        self.settings = settings
        #: the jobs this process runs now: the robot's, and the one claimed ahead
        self.running_jobs: set[int] = set()
        #: the job claimed ahead of the running one (claim_ahead.py), and its claim
        self._ahead: JobAhead | None = None
        self._ahead_claim: threading.Thread | None = None
        #: a claim ahead whose answer was lost: the server may count a job as ours
        self._ahead_unsure = False
        #: the CPUs this worker may use, read before any episode pinned a thread
        self._cpus = os.sched_getaffinity(0)
        #: held while a job or an operator's self-test uses the robot
        self.robot_lock = threading.Lock()
        #: jobs whose kept end a thread is sending again, under its lock
        self._resending: set[int] = set()
        self._resending_lock = threading.Lock()
        self.videos = VideoSpool(client, settings, lambda: self.robot)
        self.commands = CommandHandler(client, settings, self.robot_lock, videos=self.videos)
        self.heartbeat = Heartbeat(
            client,
            settings.robot_backend,
            settings.heartbeat_interval_s,
            settings.heartbeat_timeout_s,
            on_registered=self._on_registered,
            on_commands=self.commands.submit,
            on_answer=self._resend_kept_ends,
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
        if self.settings.render_videos:
            self.videos.start()  # with what an earlier worker process left to render

    def stop(self) -> None:
        self.heartbeat.stop()
        self.videos.stop()

    def _on_registered(self, answer: HeartbeatAnswer) -> None:
        """A job the server still counts as ours that this process is not running was
        left by an earlier worker process (crash, kill -9, power loss): it is ours to
        end, as a host error, so that it is retried elsewhere at once -- unless it ran
        to its end here and only the server had not heard it all yet."""
        for stale in (answer.job_id, answer.next_job_id):
            if stale is not None and stale not in self.running_jobs:
                self._end_stale(stale, answer.robot)

    def _end_stale(self, stale: int, robot: str, reason: str | None = None) -> None:
        """``stale``: a job the server counts as this robot's that this process does not
        run: ended (a host error: ``reason``, by default a restarted worker), or sent
        again when its end was kept on this PC."""
        if self._resend_kept_end(stale):
            return
        log.warning("event=stale_job job=%s robot=%s", stale, robot)
        result = deliver(
            "state_host_error",
            functools.partial(
                self.client.report_state,
                stale,
                JobStatus.HOST_ERROR,
                reason or f"the worker of robot {robot} restarted during the job",
            ),
            self.settings.control_report_patience_s,
            f"job={stale} robot={robot}",
        )
        if not isinstance(result, ApiError):
            log.info("event=stale_job_handed_back job=%s robot=%s", stale, robot)

    def _resend_kept_ends(self, answer: HeartbeatAnswer) -> None:
        """The server still counts a job as this robot's that ended here and whose end
        is kept (the server did not take it within the patience, e.g. an API outage longer
        than it): sent again now, while the worker runs, not only at its next start."""
        for job_id in (answer.job_id, answer.next_job_id):
            if job_id is not None and job_id not in self.running_jobs:
                self._resend_kept_end(job_id)

    def _resend_kept_end(self, job_id: int) -> bool:
        """Send the kept end of ``job_id`` again in a thread (one at a time per job);
        False when none is kept."""
        with self._resending_lock:
            if job_id in self._resending:
                return True
            pending = find_pending(self.settings.work_dir, job_id)
            if pending is None:
                return False
            self._resending.add(job_id)
        job_dir, report = pending
        log.warning("event=final_report_resumed job=%s robot=%s", job_id, self.robot)

        def send() -> None:
            try:
                self.job_end.send(report, job_dir)
            finally:
                with self._resending_lock:
                    self._resending.discard(job_id)

        threading.Thread(target=send, name=f"trifinger-final-report-{job_id}", daemon=True).start()
        return True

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
        with self.robot_lock:  # an operator's self-test in progress ends first
            status = self._run(claim)
            # the jobs claimed ahead, each handed the robot once the one before has ended
            while (ahead := self._take_ahead()) is not None:
                ahead.hand_over(self._robot_is_for(ahead.claim.id))
                ahead.join()
        return status

    # -- claim ahead (claim_ahead.py) ------------------------------------------------
    def _claim_ahead_soon(self, current: JobClaimed) -> None:
        """The current job nears its end: claim the next one, in a thread (the episode
        goes on meanwhile)."""
        claiming = self._ahead_claim
        if (
            not self.settings.claim_ahead
            or self._ahead is not None
            or (claiming is not None and claiming.is_alive())
        ):
            return
        self._ahead_claim = threading.Thread(
            target=self._claim_ahead,
            args=(current,),
            name=f"trifinger-claim-after-{current.id}",
            daemon=True,
        )
        self._ahead_claim.start()

    def _claim_ahead(self, current: JobClaimed) -> None:
        # started from an episode's thread, pinned to the fast clock's shared CPU
        # (cpu_affinity.py): this thread, the next job's and all they start get every CPU
        os.sched_setaffinity(0, self._cpus)
        context = f"job={current.id} robot={self.robot}"
        if self.commands.pending or self.heartbeat.cancel_requested(current.id):
            return  # an operator's self-test waits for the robot; a cancelled job ends
        result = deliver(
            "claim_next",
            functools.partial(self.client.claim_next, self.robot),
            self.settings.claim_patience_s,
            context,
        )
        if isinstance(result, ApiError):
            log.warning("event=claim_ahead_failed %s error=%r", context, str(result))
            self._ahead_unsure = True
            return
        if result.job is None:
            log.info("event=claim_ahead_none %s reason=%r", context, result.reason)
            return
        log.info(
            "event=claimed_ahead job=%s after=%s robot=%s", result.job.id, current.id, self.robot
        )
        ahead = JobAhead(
            result.job,
            self._run_ahead,
            functools.partial(self.heartbeat.cancel_requested, result.job.id),
        )
        self.running_jobs.add(result.job.id)
        self._ahead = ahead
        ahead.start()

    def _run_ahead(self, ahead: JobAhead) -> None:
        try:
            self.prefetcher.wait_for(ahead.claim.id, self.settings.build_timeout_s)
            self._run(ahead.claim, ahead)
        except Exception:  # _run ends every job; this thread must not die silently
            log.exception("event=job_ahead_crashed job=%s robot=%s", ahead.claim.id, self.robot)

    def _take_ahead(self) -> JobAhead | None:
        """After a job's end: the job claimed ahead of it, once its claim is answered."""
        claiming, self._ahead_claim = self._ahead_claim, None
        if claiming is not None:
            claiming.join()
        ahead, self._ahead = self._ahead, None
        if ahead is None and self._ahead_unsure:
            self._ahead_unsure = False
            answer = self.heartbeat.beat()
            if answer is not None:  # a claim whose answer was lost: ended as stale
                self._on_registered(answer)
        return ahead

    def _robot_is_for(self, job_id: int) -> bool:
        """Whether the server now counts ``job_id`` as this robot's current job: it does
        unless the robot went out of service (drained, deactivated) or the job was
        cancelled. Asked until answered, within the claim's patience."""
        deadline = time.monotonic() + self.settings.claim_patience_s
        while True:
            answer = self.heartbeat.beat()
            if answer is not None and answer.job_id == job_id:
                return not answer.cancel_requested
            if answer is not None:
                if answer.next_job_id == job_id:
                    # still next to a job this worker has ended without the server
                    # hearing it (a job lost to the server): ended, so it is not stranded
                    self._end_stale(job_id, self.robot, _NOT_HANDED_OVER)
                return False
            if time.monotonic() > deadline:
                log.warning("event=handover_unconfirmed job=%s robot=%s", job_id, self.robot)
                self._end_stale(job_id, self.robot, _NOT_HANDED_OVER)
                return False
            time.sleep(1.0)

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
            goal_offset=claim.goal_offset,
            action_noise=claim.action_noise,
            record_images=claim.record_images,
            # faults an operator injected (drills, tests): every new simulated robot
            faults=self.commands.faults,
            info={"job_id": claim.id, "attempt": claim.attempt},
        )

    def _run(self, claim: JobClaimed, ahead: JobAhead | None = None) -> JobStatus:
        """Run one claimed job to its end, sent; ``ahead``: a job claimed ahead, which
        waits for the robot once its policy is ready."""
        self.running_jobs.add(claim.id)
        try:
            return self._run_job(claim, ahead)
        finally:
            self.running_jobs.discard(claim.id)

    def _run_job(self, claim: JobClaimed, ahead: JobAhead | None) -> JobStatus:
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
                functools.partial(self._claim_ahead_soon, claim),
                claims_during_last_episode(order.clock),
            )
            outcome = run_repository_job(
                RepositoryJobRequest(claim.repository, claim.ref, order),
                job_dir,
                self.settings,
                observer=observer,
                should_stop=lambda: self.heartbeat.cancel_requested(claim.id) or reporter.lost,
                await_robot=None if ahead is None else ahead.await_robot,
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
        handed_back = (
            ahead is not None
            and ahead.decided
            and not ahead.handed_over
            and not self.heartbeat.cancel_requested(claim.id)
        )
        if handed_back:
            # back in the queue by the server's decision: a new attempt, not ours to end
            log.info("event=job_handed_back %s", context)
            reporter.close()
            shutil.rmtree(job_dir, ignore_errors=True)
            return status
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
        video, no_video = self._take_videos(claim, status, outcome)
        if reporter.lost:
            log.warning("event=job_not_reported %s reason=lost_to_server", context)
            shutil.rmtree(job_dir, ignore_errors=True)
            if video is not None:
                self.videos.drop(video)
            return status
        job_end.send(report, job_dir)
        log.info("event=job_end_sent %s t=%.3f", context, time.time())
        if video is not None:
            self.videos.release(video)
        elif no_video is not None:
            self.videos.report_unavailable(claim.id, claim.attempt, no_video)
        return status

    def _take_videos(
        self, claim: JobClaimed, status: JobStatus, outcome: JobOutcome | None
    ) -> tuple[VideoOrder | None, str | None]:
        """The job's log kept for its videos, before its folder goes; or None and why the
        job gets none (None too when it asked for none, or will be retried: a host
        error's next attempt gets them)."""
        if not (claim.render_videos and status.is_final):
            return None, None
        if not self.settings.render_videos:
            return (
                None,
                f"robot {self.robot} renders no videos (its worker's render_videos setting)",
            )
        no_episode = "the job ran no episode to show"
        if outcome is None:
            return None, no_episode
        try:
            order = self.videos.take(claim.id, claim.attempt, outcome.out_dir / EPISODES_FILE)
        except SpoolFull as full:
            return None, str(full)
        return order, None if order is not None else no_episode
