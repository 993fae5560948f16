"""A job on one robot: start the policy, run its episodes, reset, self-test, report.

Order (``docs/design.md``, "A job on one robot"): for each episode,
fingers to the start pose, the deterministic goal of (robot, episode), the episode, the
cube moved off the barrier -- after *every* episode, the last one and a broken-off one
included; then the self-test, then the cube re-centred (for the next job: not on a
simulated robot, whose world ends with the job). So the self-test never starts
with the cube where the policy left it. ``report.json`` is written last: its presence
means the job's outputs are complete; its disk space is reserved before the episodes, so
a full disk still yields one.

The robot is acquired only once the policy process is ready, so a policy that cannot
even start never moves the robot. Once the robot has moved, whatever happens, it ends
at zero torque and gets its self-test.

The file is one class, :class:`JobRunner`, whose stages (prepare, start the policy,
episodes, robot checks, outputs) follow each other top to bottom as a job does; split,
the order a reviewer must check would be spread over files.

What to run, and what a job's end is, are in ``job_types.py`` (imported here under
their names, for the runner's callers): an immutable :class:`JobOrder` or
:class:`JobSpec` in, one complete :class:`JobOutcome` out.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from trifinger_cluster.datasets.episode_log import EpisodeLogWriter
from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.spaces import flat_size

from .backend import RobotBackend
from .control_loop import (
    ClockMode,
    ControlLoop,
    FastClock,
    RealtimeClock,
)
from .cpu_affinity import background_cpus, pin_process_tree, pinned, shared_cpu
from .disk_reserve import RESERVE_FILE, DiskReserve, disk_is_full
from .faults import Fault
from .goals import goal_for
from .job_types import (
    BUILD_OUTPUT_FILE,
    EPISODES_FILE,
    INFO_FILE,
    REPORT_FILE,
    RESULTS_FILE,
    REWARD_PLOT_FILE,
    USER_STDERR_FILE,
    USER_STDOUT_FILE,
    Artifact,
    JobObserver,
    JobOrder,
    JobOutcome,
    JobSpec,
    PolicyLaunch,
    PreparationFailed,
    Prepared,
    Preparer,
    SilentObserver,
)
from .output_capture import DEFAULT_CAP_BYTES, CappedCapture
from .pacing import PacedRobot
from .policy_process import (
    PolicyFailure,
    PolicyProcess,
    PolicyStopped,
)
from .realtime_gate import realtime_episodes
from .realtime_priority import realtime_priority
from .resets import load_cube_reset_trajectory, move_fingers_to_initial, reset_cube
from .results import episode_summary, latency_budget_ms, plot_rewards, write_results
from .self_test import SelfTestReport, run_self_test
from .sim_backend import SimRobot

__all__ = [
    "BUILD_OUTPUT_FILE",
    "EPISODES_FILE",
    "INFO_FILE",
    "REPORT_FILE",
    "RESULTS_FILE",
    "REWARD_PLOT_FILE",
    "USER_STDERR_FILE",
    "USER_STDOUT_FILE",
    "Artifact",
    "JobObserver",
    "JobOrder",
    "JobOutcome",
    "JobRunner",
    "JobSpec",
    "PolicyLaunch",
    "PreparationFailed",
    "Prepared",
    "Preparer",
    "SilentObserver",
    "run_job",
    "sha256_of",
    "sim_robot_factory",
]

log = logging.getLogger(__name__)

WARM_UP_STAGE = "the policy's warm-up"
IMAGE_OBS_REALTIME_MESSAGE = (
    "the policy asks for camera images (PolicyConfig.image_obs = True), but rendering "
    "three cameras on the CPU takes about 0.3 s a frame, far too slow for the realtime "
    "clock; run it on the fast clock (--clock fast) or set image_obs = False"
)
RECORD_IMAGES_REALTIME_MESSAGE = (
    "the job records camera images, but rendering three cameras on the CPU takes about "
    "0.3 s a frame, far too slow for the realtime clock; record images on the fast clock "
    "only (--clock fast)"
)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _write_json(path: Path, document: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _status_of_episode_end(end: EpisodeEnd) -> JobStatus:
    if end.is_user_failure:
        return JobStatus.FAILED
    if end.is_host_failure:
        return JobStatus.HOST_ERROR
    if end is EpisodeEnd.CANCELLED:
        return JobStatus.CANCELLED
    return JobStatus.SUCCEEDED


def _noise_seed(spec: JobOrder) -> int:
    """The job's share of its episodes' noise seeds: its id on the cluster (so a retried
    attempt draws the same noise), 0 for a local run."""
    job_id = spec.info.get("job_id")
    return job_id if isinstance(job_id, int) else 0


RobotFactory = Callable[[int, bool], RobotBackend]


def sim_robot_factory(faults: Sequence[Fault] = ()) -> RobotFactory:
    def make(robot_id: int, render_cameras: bool) -> RobotBackend:
        robot = SimRobot(robot_id, render_cameras=render_cameras)
        for fault in faults:
            robot.inject_fault(fault)
        return robot

    return make


class JobRunner:
    """Runs one job: ``spec`` is a :class:`JobSpec` with ``launch``, or a
    :class:`JobOrder` with ``prepare``, whose :class:`Prepared` gives the spec and the
    launch (fetching and building are the job's first stage, inside its wall time)."""

    def __init__(
        self,
        spec: JobOrder,
        out_dir: Path,
        launch: PolicyLaunch | None = None,
        observer: JobObserver | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        robot_factory: RobotFactory | None = None,
        prepare: Preparer | None = None,
        output_cap_bytes: int = DEFAULT_CAP_BYTES,
        await_robot: Callable[[], bool] | None = None,
        realtime_gate_file: Path | None = None,
    ) -> None:
        if prepare is None and not isinstance(spec, JobSpec):
            raise TypeError("a JobOrder needs prepare= to name its policy class")
        self.order = spec
        self.out_dir = Path(out_dir)
        self.launch = launch or PolicyLaunch()
        self.observer = observer or SilentObserver()
        self.should_stop = should_stop
        self.robot_factory = robot_factory or sim_robot_factory(spec.faults)
        self.prepare = prepare
        #: fast clock: loop and policy share one CPU (see cpu_affinity)
        self.cpu = shared_cpu() if spec.clock is ClockMode.FAST else None
        self.output_cap_bytes = output_cap_bytes
        #: a job claimed ahead: blocks once its policy is ready until the robot's current
        #: job has ended; False: the robot was not handed over (claim-ahead, robot_worker.py)
        self.await_robot = await_robot
        #: held around realtime episodes: the host's video renderers pause meanwhile
        self.realtime_gate_file = realtime_gate_file
        self.records: list[EpisodeRecord] = []
        self.summaries: list[dict[str, Any]] = []
        self.self_test: SelfTestReport | None = None
        #: seconds of each warm-up call before the first episode
        self.warm_up_latency_s: list[float] = []
        self._cube_reset_trajectory = load_cube_reset_trajectory()
        self._reserve = DiskReserve(self.out_dir)
        #: an episode moved the cube and it has not been moved off the barrier since
        self._cube_needs_reset = False
        self.started_at = _now()
        #: info.json's facts: the order's, then what preparing added (the commit, ...)
        self.info: Mapping[str, Any] = spec.info
        self._deadline = None if spec.wall_time_s is None else time.monotonic() + spec.wall_time_s

    def _timed_out(self) -> bool:
        return self._deadline is not None and time.monotonic() > self._deadline

    def _stop_requested(self) -> bool:
        return self.should_stop() or self._timed_out()

    # -- entry point ---------------------------------------------------------------
    def run(self) -> JobOutcome:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._reserve.take()
        status, message = JobStatus.HOST_ERROR, "job runner did not finish"
        try:
            self._write_info(self.order)
            status, message = self._run()
            status, message = self._apply_limits(status, message)
        except Exception as error:
            log.exception("event=job_crashed robot=%s", self.order.robot_id)
            status, message = JobStatus.HOST_ERROR, f"worker error: {type(error).__name__}: {error}"
        report = self._write_report(status, message)
        # writing the report may have found the outputs incomplete (a full disk)
        status, message = JobStatus(report["status"]), str(report["message"])
        self.observer.on_status(status, message)
        commit = self.info.get("commit")
        return JobOutcome(
            status,
            message,
            report,
            self.out_dir,
            commit=commit if isinstance(commit, str) else None,
            aggregate=report["aggregate"],
            self_test=report["self_test"],
            artifacts=tuple(
                Artifact(name, entry["sha256"], entry["size"])
                for name, entry in report["artifacts"].items()
            ),
        )

    def _limit_hit(self) -> str | None:
        check = self.launch.limits_exceeded
        return None if check is None else check()

    def _apply_limits(self, status: JobStatus, message: str) -> tuple[JobStatus, str]:
        """A job whose processes hit a job-wide limit (memory, processes, disk) failed,
        whatever it looked like: the policy was OOM-killed, or an episode "succeeded"
        while a child of the policy died. The limit is named first; it is the fix."""
        hit = self._limit_hit()
        if hit is None or status is JobStatus.CANCELLED:
            return status, message
        if self.self_test is not None and not self.self_test.passed:
            # the robot failed its own checks: that stays ours
            return status, f"{message}; also {hit}"
        if hit in message:
            return JobStatus.FAILED, message
        return JobStatus.FAILED, f"{hit} ({message})"

    def _run(self) -> tuple[JobStatus, str]:
        if self.order.record_images and self.order.clock is ClockMode.REALTIME:
            # the server refuses such a request; an order that still gets here fails
            # before anything is fetched or started
            return JobStatus.FAILED, RECORD_IMAGES_REALTIME_MESSAGE
        self.observer.on_status(JobStatus.PREPARING, "preparing the policy")
        if self.prepare is not None:
            try:
                prepared = self.prepare()
            except PreparationFailed as failure:
                return failure.status, failure.message
            self.launch = prepared.launch
            spec = prepared.spec
            self.info = spec.info
            self._write_info(spec)
        else:
            assert isinstance(self.order, JobSpec)  # checked in __init__
            spec = self.order
        if not (self.out_dir / BUILD_OUTPUT_FILE).exists():
            (self.out_dir / BUILD_OUTPUT_FILE).write_text(
                "no build step: the policy was imported from its source directory\n",
                encoding="utf-8",
            )
        if self.should_stop():
            return JobStatus.CANCELLED, "cancelled before the policy started"
        if self._timed_out():
            return JobStatus.TIMED_OUT, (
                f"the job exceeded its wall-time limit of {spec.wall_time_s:g} s while preparing"
            )
        with (
            CappedCapture(self.out_dir / USER_STDOUT_FILE, self.output_cap_bytes) as stdout,
            CappedCapture(self.out_dir / USER_STDERR_FILE, self.output_cap_bytes) as stderr,
        ):
            try:
                policy = PolicyProcess.start(
                    spec.task,
                    spec.policy_class,
                    spec.episode_length or spec.task.episode_length,
                    python_path=self.launch.python_path,
                    **({"python": self.launch.python} if self.launch.python else {}),
                    env=self.launch.env,
                    wrap_command=self.launch.wrap_command,
                    cpu=self.cpu,
                    # a job claimed ahead starts off the CPU of the episode still running
                    start_on=(
                        background_cpus()
                        if self.await_robot is not None and self.cpu is not None
                        else None
                    ),
                    cwd=self.launch.cwd,
                    stdout=stdout.write_fd,
                    stderr=stderr.write_fd,
                    startup_timeout_s=spec.startup_timeout_s,
                    step_timeout_s=spec.step_timeout_s,
                    first_action_timeout_s=spec.first_action_timeout_s,
                    should_stop=self._stop_requested,
                )
            except PolicyStopped:
                if self._timed_out():
                    return JobStatus.TIMED_OUT, (
                        f"the job exceeded its wall-time limit of {spec.wall_time_s:g} s "
                        "while the policy was starting"
                    )
                return JobStatus.CANCELLED, "cancelled while the policy was starting"
            except PolicyFailure as failure:
                return (
                    JobStatus.FAILED,
                    f"policy failed to start ({failure.stage}): {failure.message}",
                )
            finally:
                # Only the policy holds the write ends now: its exit ends the capture.
                stdout.close_write_end()
                stderr.close_write_end()
            try:
                assert policy.info is not None
                if policy.info.image_obs and spec.clock is ClockMode.REALTIME:
                    return JobStatus.FAILED, IMAGE_OBS_REALTIME_MESSAGE
                refused = self._wait_for_robot()
                if refused is not None:
                    return refused
                if self.await_robot is not None and self.cpu is not None:
                    pin_process_tree(policy.process.pid, self.cpu)
                return self._run_on_robot(spec, policy)
            finally:
                policy.shutdown()

    def _wait_for_robot(self) -> tuple[JobStatus, str] | None:
        """A job claimed ahead waits, its policy ready, for the robot's current job to
        end; that wait is the robot's, not counted in this job's wall time. None: the
        robot is this job's now."""
        if self.await_robot is None:
            return None
        started = time.monotonic()
        handed_over = self.await_robot()
        if self._deadline is not None:
            self._deadline += time.monotonic() - started
        if handed_over:
            return None
        if self.should_stop():
            return JobStatus.CANCELLED, "cancelled while waiting for the robot"
        return JobStatus.CANCELLED, "the robot was not handed over to this job"

    def _run_on_robot(self, spec: JobSpec, policy: PolicyProcess) -> tuple[JobStatus, str]:
        assert policy.info is not None
        robot = self.robot_factory(spec.robot_id, policy.info.image_obs or spec.record_images)
        robot.set_camera_images(False)
        try:
            try:
                status, message = self._run_episodes(spec, robot, policy)
            except Exception as error:
                # Ours (a full disk, the log writer, ...), never the policy's: the robot
                # still gets its reset and self-test below.
                log.exception("event=episodes_crashed robot=%s", spec.robot_id)
                status = JobStatus.HOST_ERROR
                message = f"worker error during the episodes: {type(error).__name__}: {error}"
                if disk_is_full(self.out_dir):
                    # the error alone names a file, not the cause an operator has to fix
                    message = f"the robot PC's disk is full ({self.out_dir}); {message}"
            policy.shutdown()
            if not spec.post_job_checks:
                # the local validator: a simulated robot thrown away afterwards
                return status, message
            return self._check_robot(robot, status, message)
        finally:
            robot.shutdown()

    def _check_robot(
        self, robot: RobotBackend, status: JobStatus, message: str
    ) -> tuple[JobStatus, str]:
        """Steps 5 and 6 of the job: self-test, then the cube back near the centre.

        The cube was moved off the barrier after the last episode (step 3); if the
        episodes broke off before that, it happens here, so the self-test never starts
        with the cube where the policy left it. Step 6 readies the robot for the next
        job; a simulated robot's world ends with this job (``robot.shutdown()`` in
        ``_run_on_robot``), so it is skipped there: 9,350 ticks nobody would see.
        """
        if self._cube_needs_reset:
            self._reset_cube(robot)
        self.observer.on_status(JobStatus.SELF_TEST, "self-test")
        self.self_test = run_self_test(robot)
        if not isinstance(robot, SimRobot):
            self._reset_cube(robot)
        if self.self_test.passed:
            return status, message
        summary = self.self_test.summary()
        log.warning("event=self_test_failed robot=%s %s", self.order.robot_id, summary)
        if status is JobStatus.SUCCEEDED or status is JobStatus.HOST_ERROR:
            return JobStatus.HOST_ERROR, summary
        return status, f"{message}; {summary}"

    def _reset_cube(self, robot: RobotBackend) -> None:
        """The seed's recorded trajectory: moves the cube off the barrier, towards the centre."""
        reset_cube(robot, self._cube_reset_trajectory)
        self._cube_needs_reset = False

    def _warm_up(self, loop: ControlLoop, goal: Goal) -> None:
        seconds = loop.warm_up(goal, self.order.warm_up_calls)
        self.warm_up_latency_s = seconds
        log.info(
            "event=policy_warm_up robot=%s calls_ms=%s",
            self.order.robot_id,
            ",".join(f"{s * 1000:.1f}" for s in seconds),
        )

    def _run_episodes(
        self, spec: JobSpec, robot: RobotBackend, policy: PolicyProcess
    ) -> tuple[JobStatus, str]:
        if spec.clock is ClockMode.REALTIME:
            paced = PacedRobot(robot)
            robot = paced
            clock: FastClock | RealtimeClock = RealtimeClock(paced)
        else:
            paced = None
            clock = FastClock(spec.charge_policy_time)
        loop = ControlLoop(
            spec.task,
            robot,
            policy,
            clock,
            episode_length=spec.episode_length,
            should_stop=self._stop_requested,
            on_progress=self.observer.on_step,
            action_noise=spec.action_noise,
            noise_seed=_noise_seed(spec),
            record_images=spec.record_images,
        )
        self.observer.on_status(JobStatus.RUNNING, f"{spec.n_episodes} episodes")
        status, message = JobStatus.SUCCEEDED, f"{spec.n_episodes} episodes completed"
        gate = self.realtime_gate_file if paced is not None else None
        with (
            realtime_episodes(gate),
            EpisodeLogWriter(
                self.out_dir / EPISODES_FILE,
                spec.task,
                spec.robot_id,
                flat_size(spec.task),
                file_attrs={"clock": spec.clock.value, "policy_class": spec.policy_class},
            ) as writer,
        ):
            for index in range(spec.n_episodes):
                self.observer.on_episode_start(index, spec.n_episodes)
                holding = move_fingers_to_initial(robot, camera_images=loop.needs_camera_images)
                self._cube_needs_reset = True
                goal = goal_for(spec.task, spec.robot_id, spec.goal_offset + index)
                stage = f"the reset of episode {index}"
                try:
                    if index == 0 and spec.warm_up_calls:
                        stage = WARM_UP_STAGE
                        self._warm_up(loop, goal)
                        stage = f"the reset of episode {index}"
                    policy.reset(index)
                except PolicyStopped:
                    if self._timed_out():
                        return JobStatus.TIMED_OUT, (
                            f"the job exceeded its wall-time limit of {spec.wall_time_s:g} s "
                            f"(at {stage})"
                        )
                    return JobStatus.CANCELLED, f"cancelled at {stage}"
                except PolicyFailure as failure:
                    if stage == WARM_UP_STAGE:
                        return JobStatus.FAILED, failure.message
                    return JobStatus.FAILED, f"episode {index}: {failure.message}"
                if paced is not None:
                    paced.restart_clock()
                robot.set_camera_images(True)
                # the policy's answer is awaited on the wall clock: its host runs just
                # below the loop, so a busy machine cannot make it late
                priority = (
                    realtime_priority(policy_pid=policy.process.pid)
                    if paced is not None
                    else contextlib.nullcontext()
                )
                with priority, pinned(self.cpu):
                    record = loop.run_episode(index, goal, holding)
                robot.set_camera_images(False)
                self.records.append(record)
                writer.write_episode(record)
                summary = episode_summary(record, latency_budget_ms(spec.task))
                self.summaries.append(summary)
                self.observer.on_episode_end(summary)
                log.info(
                    "event=episode_end robot=%s episode=%d end=%s return=%.3f late_steps=%d",
                    spec.robot_id,
                    index,
                    record.end.value,
                    summary["return"],
                    summary["late_steps"],
                )
                # Step 3 of the seed's order, after every episode, the last included
                # (the validator's robot is thrown away after its last episode).
                if spec.post_job_checks or index < spec.n_episodes - 1:
                    self._reset_cube(robot)
                hit = self._limit_hit()
                if hit is not None:
                    # no further episodes for a job past its limits; run() names the limit
                    status, message = JobStatus.FAILED, f"episode {index}: {hit}"
                    break
                if record.end is not EpisodeEnd.COMPLETED:
                    status = _status_of_episode_end(record.end)
                    message = f"episode {index}: {record.message}"
                    if record.end is EpisodeEnd.CANCELLED and self._timed_out():
                        status = JobStatus.TIMED_OUT
                        message = (
                            f"the job exceeded its wall-time limit of {spec.wall_time_s:g} s "
                            f"(episode {index}, after {record.n_steps} steps)"
                        )
                    break
                if self._stop_requested():
                    status = JobStatus.TIMED_OUT if self._timed_out() else JobStatus.CANCELLED
                    message = f"stopped after episode {index}"
                    break
        return status, message

    # -- outputs -----------------------------------------------------------------
    def _write_info(self, spec: JobOrder) -> None:
        """info.json: the order's facts at the start, the spec's once it is known."""
        info = {
            **spec.info,
            "task": spec.task.name.value,
            "robot_id": spec.robot_id,
            "policy_class": spec.policy_class if isinstance(spec, JobSpec) else "",
            "n_episodes": spec.n_episodes,
            "episode_length": spec.episode_length or spec.task.episode_length,
            "clock": spec.clock.value,
            "charge_policy_time": spec.charge_policy_time,
            "faults": [repr(f) for f in spec.faults],
            "action_noise": None if spec.action_noise is None else str(spec.action_noise),
            "record_images": spec.record_images,
            "started_at": self.started_at,
        }
        _write_json(self.out_dir / INFO_FILE, info)

    def _write_report(self, status: JobStatus, message: str) -> dict[str, Any]:
        spec = self.order
        # the space held back for exactly this moment, in case the disk is full now
        self._reserve.release()
        aggregate: Any = None
        try:
            results = write_results(
                self.out_dir / RESULTS_FILE, spec.task, spec.robot_id, self.summaries
            )
            aggregate = results["aggregate"]
        except OSError as error:
            log.exception("event=results_write_failed robot=%s", spec.robot_id)
            if status is JobStatus.SUCCEEDED:
                status = JobStatus.HOST_ERROR
            message = f"{message}; results.json could not be written: {error}"
        if self.records:
            try:
                plot_rewards(self.out_dir / REWARD_PLOT_FILE, self.records, spec.task)
            except Exception:
                log.exception("event=plot_failed robot=%s", spec.robot_id)
        artifacts: dict[str, Any] = {}
        for path in sorted(self.out_dir.iterdir()):
            if (
                path.is_file()
                and path.name not in (REPORT_FILE, RESERVE_FILE)
                and not path.name.endswith(".tmp")
            ):
                artifacts[path.name] = {"sha256": sha256_of(path), "size": path.stat().st_size}
        report = {
            "status": status.value,
            "message": message,
            "task": spec.task.name.value,
            "robot_id": spec.robot_id,
            "episodes_completed": sum(1 for r in self.records if r.end is EpisodeEnd.COMPLETED),
            "episodes_requested": spec.n_episodes,
            "self_test": None if self.self_test is None else self.self_test.to_dict(),
            "warm_up_ms": [round(s * 1000, 3) for s in self.warm_up_latency_s],
            "started_at": self.started_at,
            "finished_at": _now(),
            "aggregate": aggregate,
            "artifacts": artifacts,
        }
        _write_json(self.out_dir / REPORT_FILE, report)
        return report


def run_job(spec: JobSpec, out_dir: Path, **kwargs: Any) -> JobOutcome:
    return JobRunner(spec, out_dir, **kwargs).run()
