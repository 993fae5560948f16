"""The realtime clock's wake-ups: the policy runs just below the loop's real-time
priority inside ``realtime_priority``, found also behind a sandbox wrapper, and gets
its old priority back after; the policy host expects observations that come at a
steady pace and looks for them around then."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.policy_host import ObservationPace
from trifinger_cluster.policy_interface.wire import Channel
from trifinger_cluster.worker.realtime_priority import (
    LOOP_PRIORITY,
    policy_host_pid,
    realtime_priority,
)

# wake-ups and priorities in real time: alone on the machine
pytestmark = pytest.mark.serial

#: a stand-in for the policy host that only sleeps: its command line names the module
_HOST_ARGV = [
    sys.executable,
    "-c",
    "import time; time.sleep(60)",
    "trifinger_cluster.policy_interface.policy_host",
]


def _may_raise_priority() -> bool:
    try:
        with realtime_priority() as took:
            return took
    except OSError:
        return False


@pytest.fixture
def wrapped_host() -> Iterator[tuple[subprocess.Popen[bytes], int]]:
    """A wrapper process (as bubblewrap: it forks the host and waits) and the host pid."""
    wrapper = subprocess.Popen(["sh", "-c", '"$@"; true', "sh", *_HOST_ARGV])
    host = None
    try:
        deadline = time.monotonic() + 10
        while (host := policy_host_pid(wrapper.pid)) is None or host == wrapper.pid:
            assert time.monotonic() < deadline, "the wrapped host did not start"
            time.sleep(0.01)
        yield wrapper, host
    finally:
        if host is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(host, signal.SIGKILL)
        wrapper.kill()
        wrapper.wait()


def test_the_host_is_found_behind_a_wrapper_and_not_the_wrapper(wrapped_host):
    wrapper, host = wrapped_host
    assert host != wrapper.pid
    assert b"policy_host" in Path(f"/proc/{host}/cmdline").read_bytes()


def test_no_host_in_a_tree_without_one():
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert policy_host_pid(other.pid) is None
    finally:
        other.kill()
        other.wait()
    assert policy_host_pid(other.pid) is None  # gone: no error either


@pytest.mark.skipif(not _may_raise_priority(), reason=missing_on_host("root or CAP_SYS_NICE"))
def test_the_policy_runs_just_below_the_loop_inside_the_block_only(wrapped_host):
    wrapper, host = wrapped_host
    before = os.sched_getscheduler(host)
    with realtime_priority(policy_pid=wrapper.pid) as took:
        assert took
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        policy = os.sched_getscheduler(host)
        assert policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
        # threads and children it starts from now on are ordinary ones
        assert policy & os.SCHED_RESET_ON_FORK
        assert os.sched_getparam(host).sched_priority == LOOP_PRIORITY - 1
        # the wrapper itself does no work for the robot
        assert os.sched_getscheduler(wrapper.pid) == before
    assert os.sched_getscheduler(host) == before
    assert os.sched_getscheduler(0) != os.SCHED_FIFO


@pytest.mark.skipif(not _may_raise_priority(), reason=missing_on_host("root or CAP_SYS_NICE"))
def test_a_policy_gone_inside_the_block_is_no_error(wrapped_host):
    wrapper, host = wrapped_host
    with realtime_priority(policy_pid=wrapper.pid) as took:
        assert took
        os.kill(host, signal.SIGKILL)
        wrapper.wait()
    assert os.sched_getscheduler(0) != os.SCHED_FIFO


def _pace(enabled: bool = True) -> ObservationPace:
    pace = ObservationPace(enabled)
    pace.enabled = enabled  # whatever CPUs this test may use
    return pace


def test_observations_at_a_steady_pace_are_expected_one_interval_on():
    pace = _pace()
    pace.arrived(10.0)
    assert pace.expected_s is None  # one arrival sets no pace
    pace.arrived(10.02)
    assert pace.expected_s == pytest.approx(10.04)


@pytest.mark.parametrize("interval_s", [0.001, 1.0])
def test_no_pace_from_back_to_back_or_rare_observations(interval_s):
    pace = _pace()
    pace.arrived(10.0)
    pace.arrived(10.0 + interval_s)
    assert pace.expected_s is None


def test_a_reset_forgets_the_pace_and_disabled_sets_none():
    pace = _pace()
    pace.arrived(10.0)
    pace.arrived(10.02)
    pace.forget()
    pace.arrived(10.04)
    assert pace.expected_s is None
    off = _pace(enabled=False)
    off.arrived(10.0)
    off.arrived(10.02)
    assert off.expected_s is None


def test_awaiting_returns_at_once_when_the_frame_is_there_and_after_the_window_if_not():
    read_fd, write_fd = os.pipe()
    reply_r, reply_w = os.pipe()
    channel = Channel(read_fd, reply_w)
    try:
        pace = _pace()
        pace.expected_s = time.perf_counter() + 30.0
        os.write(write_fd, b"x")
        started = time.perf_counter()
        pace.await_frame(channel)  # data there: no wait for the expected time
        assert time.perf_counter() - started < 10.0
        os.read(read_fd, 1)
        pace.expected_s = time.perf_counter() + 0.002
        pace.await_frame(channel)  # nothing comes: back once the window is over
        assert time.perf_counter() >= pace.expected_s
    finally:
        channel.close()
        os.close(write_fd)
        os.close(reply_r)
