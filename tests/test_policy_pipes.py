"""Policies that misuse their two pipes: every wait on them is bounded.

Each test runs a real policy process. The policy writes past its policy host, straight
into the wire (``RAW_WIRE``): floods of answers, garbage, answers for the wrong step,
or it stops reading or closes a pipe. Whatever it does, the episode ends as the user's
failure (naming the step and what was wrong), and a step timeout, a cancel or the job's
wall time acts at its deadline; never a hang, never a host error.

Timing checks measure from the deadline with a bound that holds on any loaded machine
(``LATE_S``) and still fails where the stop does not act at all: the policies here hang
for 10**6 s, or until a 120 s timeout that names another cause. How fast a stop acts
(the worker's 1 s) is measured by ``bench/stop_latency.py``, not here. Where the job goes
on to the robot's reset and self-test, those come on top and are bounded separately.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import (
    CancelAfter,
    JobClock,
    policy_repo,
    processes_in,
    read_text,
    reports,
    run_repo_watched,
)
from policies import RAW_WIRE, ZERO_TORQUE, PolicyDir, write_policy
from suite_report import missing_on_host

from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.spaces import flat_size
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.policy_interface.wire import HEADER
from trifinger_cluster.worker.control_loop import ClockMode, ControlLoop, RealtimeClock
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.job import JobOutcome, JobRunner, JobSpec, PolicyLaunch
from trifinger_cluster.worker.pacing import PacedRobot
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable

#: how late after its deadline a timeout, cancel or wall time may act here: far above the
#: 1 s the worker aims at (a busy 2-CPU machine took 2.5 s), far below any fallback
LATE_S = 10.0
#: the robot's cube reset and self-test after the episodes (~10 s), generously
ROBOT_CHECKS_S = 60.0
#: one observation frame of Push on the wire
OBSERVATION_FRAME_BYTES = HEADER.size + 8 * flat_size(PUSH)

try:
    Sandbox().probe()
    _NO_SANDBOX = ""
except SandboxUnavailable as error:  # pragma: no cover - depends on the host
    _NO_SANDBOX = missing_on_host(f"the bubblewrap sandbox: {error}")
needs_sandbox = pytest.mark.skipif(bool(_NO_SANDBOX), reason=_NO_SANDBOX)


# -- the flood of the issue, in the real sandbox ------------------------------------------

#: At step 0 the policy writes a valid ACTION for each of the episode's steps, then never
#: reads again. Instead of sleeping it watches how many observation bytes wait unread in
#: its read pipe (FIONREAD, no read) and reports each change: the last one is when the
#: worker's writes stopped going through, i.e. when the worker's step clock started.
FLOOD = """
import fcntl
import struct
import termios

READ_FD = int(sys.argv[sys.argv.index("--read-fd") + 1])
WRITE_FD = int(sys.argv[sys.argv.index("--write-fd") + 1])


def flood_then_never_read(n_steps):
    frames = b"".join(
        struct.pack("<2sBBII", b"TF", 6, 0, k, 72) + bytes(72) for k in range(n_steps)
    )
    os.write(WRITE_FD, frames)
    queued = -1
    while True:
        now = time.monotonic()
        n = struct.unpack("i", fcntl.ioctl(READ_FD, termios.FIONREAD, b"0000"))[0]
        if n != queued:
            queued = n
            report(queued=n, at=now)
        time.sleep(0.002)
"""
FLOOD_GET_ACTION = "if self.step == 0:\n    flood_then_never_read(self.episode_length)\n"
FLOOD_GET_ACTION += "return np.zeros(9)"


def policy_children() -> list[int]:
    """Live children of this process that run the policy host (a job's policy, unsandboxed)."""
    found = []
    me = os.getpid()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as handle:
                stat = handle.read()
            with open(f"/proc/{entry}/cmdline", "rb") as handle:
                cmdline = handle.read()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(b")") + 2 :].split()[1])
        if ppid == me and b"policy_host" in cmdline:
            found.append(int(entry))
    return found


class GoneWatcher:
    """Notes when the job's policy processes are gone (``gone_at``, time.monotonic()),
    watching from the moment the episodes started (status RUNNING)."""

    def __init__(self, clock: JobClock, processes: Callable[[], list[int]]) -> None:
        self.clock = clock
        self.processes = processes
        self.gone_at: float | None = None
        self.seen = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while not self._done.is_set():
            if JobStatus.RUNNING in self.clock.status_at:
                if self.processes():
                    self.seen = True
                elif self.seen:
                    self.gone_at = time.monotonic()
                    return
            time.sleep(0.005)

    def __enter__(self) -> GoneWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(5)


def _last_growth(outcome: JobOutcome) -> dict[str, Any]:
    found = [r for r in reports(outcome.out_dir) if "queued" in r]
    assert found, "the policy never flooded:\n" + read_text(outcome.out_dir, "user_stderr.txt")
    return found[-1]


@needs_sandbox
def test_flood_then_silence_ends_at_the_step_timeout(tmp_path: Path) -> None:
    """The issue's reproduction: step timeout 5 s, wall time 60 s, a cancel at 10 s."""
    repo = policy_repo(tmp_path / "repo", get_action=FLOOD_GET_ACTION, extra=FLOOD, packaging=None)
    job_dir = tmp_path / "work" / "job"
    clock = JobClock()
    cancel = CancelAfter(clock, 10.0)
    with GoneWatcher(clock, lambda: processes_in(job_dir / "sandbox")) as watcher:
        outcome = run_repo_watched(
            repo.url,
            job_dir,
            clock,
            cancel,
            episode_length=300,
            step_timeout_s=5.0,
            job_wall_time_s=60.0,
        )
    returned = time.monotonic()
    assert outcome.status is JobStatus.FAILED, outcome.message
    last = _last_growth(outcome)
    # the observations that fit the pipe went through; the next one could not
    blocked_step = 1 + last["queued"] // OBSERVATION_FRAME_BYTES
    assert blocked_step < 300
    for part in (
        "episode 0",
        "stopped reading its observations",
        f"step {blocked_step} could not be written within 5 s",
    ):
        assert part in outcome.message, (part, outcome.message)
    # The step's deadline is 5 s after that send began, right after the last growth.
    # By then the episode is over and the policy process gone (killed at once: it
    # would never read a SHUTDOWN).
    assert watcher.gone_at is not None
    assert 5.0 - 0.05 <= watcher.gone_at - last["at"] <= 5.0 + LATE_S, watcher.gone_at - last["at"]
    assert cancel.at is not None and watcher.gone_at < cancel.at, "the cancel acted first"
    # then the robot's reset and self-test, and the job returns
    assert returned - watcher.gone_at < ROBOT_CHECKS_S
    assert outcome.report["self_test"]["passed"]


@needs_sandbox
def test_flood_then_silence_is_cancelled(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", get_action=FLOOD_GET_ACTION, extra=FLOOD, packaging=None)
    job_dir = tmp_path / "work" / "job"
    clock = JobClock()
    cancel = CancelAfter(clock, 8.0)
    with GoneWatcher(clock, lambda: processes_in(job_dir / "sandbox")) as watcher:
        outcome = run_repo_watched(
            repo.url,
            job_dir,
            clock,
            cancel,
            episode_length=300,
            step_timeout_s=120.0,
            job_wall_time_s=300.0,
        )
    assert outcome.status is JobStatus.CANCELLED, outcome.message
    last = _last_growth(outcome)
    assert cancel.at is not None
    # the cancel came while the worker was stuck writing the next observation
    assert last["at"] < cancel.at - 1.0
    blocked_step = 1 + last["queued"] // OBSERVATION_FRAME_BYTES
    assert outcome.message == f"episode 0: cancelled at step {blocked_step}"
    assert watcher.gone_at is not None
    assert 0 <= watcher.gone_at - cancel.at <= LATE_S, watcher.gone_at - cancel.at


# -- the job's wall time and a cancel, through JobRunner --------------------------------------


def _run_job(
    policy: PolicyDir,
    out: Path,
    clock: JobClock,
    should_stop: Callable[[], bool] = lambda: False,
    **spec_kwargs: Any,
) -> JobOutcome:
    spec_kwargs.setdefault("clock", ClockMode.FAST)
    spec_kwargs.setdefault("episode_length", 300)
    spec = JobSpec(
        task=PUSH, robot_id=1, policy_class=policy.class_path, n_episodes=1, **spec_kwargs
    )
    runner = JobRunner(
        spec,
        out,
        launch=PolicyLaunch(python_path=[policy.path]),
        observer=clock,
        should_stop=should_stop,
    )
    return runner.run()


#: the flood for a policy written by tests/policies.py (no report(): a file instead)
FLOOD_AND_WAIT = """
if self.step == 0:
    frames = b"".join(frame(k) for k in range(self.episode_length))
    os.write(WRITE_FD, frames)
    (POLICY_DIR / "flooded").write_text(str(time.monotonic()))
    time.sleep(10**6)
return np.zeros(9)
"""


def test_flood_ends_at_the_wall_time(tmp_path: Path) -> None:
    policy = write_policy(tmp_path, FLOOD_AND_WAIT, extra=RAW_WIRE)
    clock = JobClock()
    started = time.monotonic()
    with GoneWatcher(clock, policy_children) as watcher:
        outcome = _run_job(policy, tmp_path / "out", clock, wall_time_s=10.0, step_timeout_s=120.0)
    assert outcome.status is JobStatus.TIMED_OUT, outcome.message
    assert outcome.message.startswith("the job exceeded its wall-time limit of 10 s (episode 0")
    assert float((policy.package_dir / "flooded").read_text()) < started + 8.0
    # the runner's deadline is no earlier than 10 s after `started`
    assert watcher.gone_at is not None
    assert watcher.gone_at - (started + 10.0) <= LATE_S, watcher.gone_at - started


#: get_action never returns from step 3: the policy stops reading (and answering); the
#: file ``hanging`` says since when
HANG_AT_STEP_3 = """
if self.step == 3:
    # written whole, then renamed: the test reads it the moment it exists
    (POLICY_DIR / "hanging.part").write_text(str(time.monotonic()))
    (POLICY_DIR / "hanging.part").replace(POLICY_DIR / "hanging")
    time.sleep(10**6)
return np.zeros(9)
"""


def test_a_policy_that_stops_reading_is_cancelled(tmp_path: Path) -> None:
    policy = write_policy(tmp_path, HANG_AT_STEP_3)
    clock = JobClock()
    cancel = CancelAfter(clock, 3.0)
    with GoneWatcher(clock, policy_children) as watcher:
        outcome = _run_job(policy, tmp_path / "out", clock, cancel, step_timeout_s=120.0)
    assert outcome.status is JobStatus.CANCELLED, outcome.message
    assert outcome.message == "episode 0: cancelled at step 3"
    assert cancel.at is not None and watcher.gone_at is not None
    assert 0 <= watcher.gone_at - cancel.at <= LATE_S, watcher.gone_at - cancel.at
    assert outcome.report["self_test"]["passed"]


def test_a_hanging_reset_is_cancelled(tmp_path: Path) -> None:
    body = """
    class Policy(PolicyBase):
        def __init__(self, action_space, observation_space, episode_length):
            pass

        @staticmethod
        def get_policy_config():
            return PolicyConfig()

        def reset(self):
            time.sleep(10**6)

        def get_action(self, observation):
            return np.zeros(9)
    """
    policy = write_policy(tmp_path, body)
    clock = JobClock()
    cancel = CancelAfter(clock, 2.0)
    with GoneWatcher(clock, policy_children) as watcher:
        outcome = _run_job(policy, tmp_path / "out", clock, cancel, startup_timeout_s=120.0)
    returned = time.monotonic()
    assert outcome.status is JobStatus.CANCELLED, outcome.message
    assert outcome.message == "cancelled at the reset of episode 0"
    assert cancel.at is not None and watcher.gone_at is not None
    assert 0 <= watcher.gone_at - cancel.at <= LATE_S, watcher.gone_at - cancel.at
    # no episode ran; after the cancel come the robot's reset and self-test
    assert clock.episode_ends == []
    assert returned - watcher.gone_at < ROBOT_CHECKS_S


@pytest.mark.parametrize("stop", ["cancel", "wall_time"])
def test_a_policy_hanging_at_startup_is_stopped(tmp_path: Path, stop: str) -> None:
    policy = write_policy(tmp_path, ZERO_TORQUE, extra="time.sleep(10**6)")
    clock = JobClock()
    started = time.monotonic()
    deadline = started + 3.0
    if stop == "cancel":
        outcome = _run_job(policy, tmp_path / "out", clock, lambda: time.monotonic() >= deadline)
        expected = (JobStatus.CANCELLED, "cancelled while the policy was starting")
    else:
        outcome = _run_job(policy, tmp_path / "out", clock, wall_time_s=3.0)
        expected = (
            JobStatus.TIMED_OUT,
            "the job exceeded its wall-time limit of 3 s while the policy was starting",
        )
    returned = time.monotonic()
    assert (outcome.status, outcome.message) == expected
    # the policy never got the robot: the whole job is over within the second
    assert outcome.report["self_test"] is None
    assert 0 <= returned - deadline <= LATE_S, returned - deadline


# -- broken protocol: the user's failure, naming the step -------------------------------------


def _episode(run_episodes: Callable[..., list[Any]], policy: PolicyDir, **kwargs: Any) -> Any:
    (record,) = run_episodes(policy, **kwargs)
    return record


def test_a_policy_that_closes_its_read_end(tmp_path: Path, run_episodes: Any) -> None:
    # It answers step 3 itself, closes its read end and waits: the worker's next
    # observation finds nobody to read it.
    body = """
    if self.step == 3:
        os.write(WRITE_FD, frame(3))
        os.close(READ_FD)
        time.sleep(10**6)
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body, extra=RAW_WIRE)
    record = _episode(run_episodes, policy, episode_length=10, step_timeout_s=60.0)
    assert record.end is EpisodeEnd.POLICY_ERROR, record.message
    assert "closed its end of a pipe" in record.message
    assert "step 4" in record.message
    assert record.n_steps == 4
    assert record.duration_s < 10


@pytest.mark.parametrize(
    ("garbage", "fragment"),
    [
        ("b'garbage-not-a-frame'", "bad frame magic b'ga'"),
        ("frame(3, kind=77)", "unknown frame kind 77"),
        ("frame(3, payload=bytes(8 * 10**6))[:12]", "ACTION frame of 8000000 bytes exceeds"),
        ("frame(3, payload=bytes(16))", "malformed action of 16 bytes"),
    ],
    ids=["bad_magic", "unknown_kind", "oversized", "short_action"],
)
def test_garbage_frames_fail_naming_the_step(
    tmp_path: Path, run_episodes: Any, garbage: str, fragment: str
) -> None:
    body = f"""
    if self.step == 3:
        os.write(WRITE_FD, {garbage})
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body, extra=RAW_WIRE)
    record = _episode(run_episodes, policy, episode_length=10, step_timeout_s=60.0)
    assert record.end is EpisodeEnd.POLICY_ERROR, record.message
    assert fragment in record.message
    assert "step 3" in record.message
    assert record.n_steps == 3


def test_a_frame_for_a_future_step_fails(tmp_path: Path, run_episodes: Any) -> None:
    body = """
    if self.step == 3:
        os.write(WRITE_FD, frame(7))
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body, extra=RAW_WIRE)
    record = _episode(run_episodes, policy, episode_length=10, step_timeout_s=60.0)
    assert record.end is EpisodeEnd.POLICY_ERROR, record.message
    assert record.message == (
        "the policy process answered step 7 before it got that step's observation "
        "(step 3 was awaited)"
    )
    assert record.n_steps == 3


def test_a_policy_that_answers_twice_per_step_fails(tmp_path: Path, run_episodes: Any) -> None:
    # every step: its own answer straight into the pipe, then the host's
    body = """
    os.write(WRITE_FD, frame(self.step))
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body, extra=RAW_WIRE)
    record = _episode(run_episodes, policy, episode_length=10, step_timeout_s=60.0)
    assert record.end is EpisodeEnd.POLICY_ERROR, record.message
    assert record.message == (
        "the policy process sent a second answer to step 0 (step 1 was awaited)"
    )
    assert record.n_steps == 1


def test_a_policy_that_stops_reading_an_image_observation(
    tmp_path: Path, run_episodes: Any
) -> None:
    # It answers steps 1..19 ahead and stops reading: the small observations fit the
    # pipe, the next one with camera images (~0.66 MB) does not.
    body = """
    if self.step == 1:
        os.write(WRITE_FD, b"".join(frame(k) for k in range(1, 20)))
        time.sleep(10**6)
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body, extra=RAW_WIRE, config="PolicyConfig(image_obs=True)")
    record = _episode(
        run_episodes, policy, episode_length=20, step_timeout_s=1.0, render_cameras=True
    )
    assert record.end is EpisodeEnd.POLICY_TIMEOUT, record.message
    assert "stopped reading its observations" in record.message
    assert 2 <= record.n_steps < 19
    assert f"step {record.n_steps} could not be written within 1 s" in record.message


def test_a_cancel_acts_while_the_realtime_clock_waits(
    tmp_path: Path, make_robot: Any, start_policy: Any
) -> None:
    policy = write_policy(tmp_path, HANG_AT_STEP_3)
    hanging = policy.package_dir / "hanging"
    process = start_policy(policy, step_timeout_s=120.0)
    robot, holding = make_robot()
    paced = PacedRobot(robot)
    cancel_at: list[float] = []

    def should_stop() -> bool:
        # 1 s after the policy started to hang in step 3
        if not cancel_at and hanging.exists():
            cancel_at.append(float(hanging.read_text()) + 1.0)
        return bool(cancel_at) and time.monotonic() >= cancel_at[0]

    loop = ControlLoop(PUSH, paced, process, RealtimeClock(paced), 10, should_stop=should_stop)
    process.reset(0)
    record = loop.run_episode(0, goal_for(PUSH, 1, 0), holding)
    ended = time.monotonic()
    assert record.end is EpisodeEnd.CANCELLED, record.message
    assert record.message == "cancelled at step 3"
    assert 0 <= ended - cancel_at[0] <= LATE_S, ended - cancel_at[0]


# -- each fd closed once ----------------------------------------------------------------------


def test_shutdown_twice_closes_each_fd_once(tmp_path: Path, start_policy: Any) -> None:
    policy = write_policy(tmp_path, ZERO_TORQUE)
    process = start_policy(policy)
    fds = (process.channel.read_fd, process.channel.write_fd)
    process.shutdown()
    for fd in fds:
        with pytest.raises(OSError):
            os.fstat(fd)
    # Files of someone else's now hold the numbers (as in a worker running its next job).
    innocent = []
    for index, fd in enumerate(fds):
        path = tmp_path / f"innocent-{index}"
        path.write_text("mine")
        opened = os.open(path, os.O_RDONLY)
        if opened != fd:  # the lowest free number may be that one already
            os.dup2(opened, fd)
            os.close(opened)
        innocent.append((fd, os.fstat(fd).st_ino))
    try:
        process.shutdown()
        process.kill()
        process.channel.close()
        for fd, inode in innocent:
            assert os.fstat(fd).st_ino == inode
            assert os.pread(fd, 4, 0) == b"mine"
    finally:
        for fd, _ in innocent:
            os.close(fd)


class GrabFdsAtSelfTest(JobClock):
    """Opens files when the self-test starts: after the job's first policy shutdown and
    before its second, so they get the numbers of the policy's closed pipes."""

    def __init__(self, folder: Path) -> None:
        super().__init__()
        self.folder = folder
        self.grabbed: list[tuple[int, int]] = []

    def on_status(self, status: Any, message: str) -> None:
        super().on_status(status, message)
        if status is JobStatus.SELF_TEST:
            for index in range(8):
                path = self.folder / f"grabbed-{index}"
                path.write_text("mine")
                fd = os.open(path, os.O_RDONLY)
                self.grabbed.append((fd, os.fstat(fd).st_ino))


def test_a_job_closes_no_fd_of_others(tmp_path: Path) -> None:
    policy = write_policy(tmp_path, ZERO_TORQUE)
    observer = GrabFdsAtSelfTest(tmp_path)
    try:
        outcome = _run_job(policy, tmp_path / "out", observer, episode_length=5)
        assert outcome.status is JobStatus.SUCCEEDED, outcome.message
        assert observer.grabbed, "the self-test never started"
        for fd, inode in observer.grabbed:
            assert os.fstat(fd).st_ino == inode, f"fd {fd} was closed or replaced by the job"
            assert os.pread(fd, 4, 0) == b"mine"
    finally:
        for fd, _ in observer.grabbed:
            os.close(fd)
