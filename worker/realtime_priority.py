"""Real-time scheduling for the robot loop, and the policy, on the realtime clock.

A real robot's control loop runs with a real-time priority, so that neither the
policy nor anything else on the PC can delay a tick. We do the same when the OS lets
us (root or CAP_SYS_NICE); when it does not, the loop runs as before and says so.

The policy is what the robot waits for: on a loaded machine, ordinary scheduling
delays its wake-up and preempts its compute by milliseconds (the step is late), under
SCHED_FIFO it is not (bench/realtime_episode.py --candidates). So inside the block
the policy host's main thread, given its pid, runs SCHED_FIFO one level below the
loop: the loop's ticks still preempt it. Only that thread, and with
SCHED_RESET_ON_FORK: threads and processes it starts afterwards are ordinary ones.
Where the policy's cgroup has no real-time budget (cgroup v1 ``cpu.rt_runtime_us`` 0,
the default) the kernel refuses; the policy then keeps its priority and the loop
says so. Kernel RT throttling (``sched_rt_runtime_us``) bounds a spinning policy.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

#: Low in the real-time range: above every normal process, below kernel threads.
LOOP_PRIORITY = 10
#: The policy host's command line names this module (also inside a sandbox wrapper).
_POLICY_HOST_MODULE = b"trifinger_cluster.policy_interface.policy_host"


def policy_host_pid(root_pid: int) -> int | None:
    """The policy host's pid: ``root_pid`` itself, or a descendant of a sandbox
    wrapper's (bubblewrap forks it, and its own command line names the module too:
    the deepest process that names it is the host); None when it is gone."""
    found: int | None = None
    pending = [root_pid]
    while pending:
        pid = pending.pop()
        try:
            if _POLICY_HOST_MODULE not in Path(f"/proc/{pid}/cmdline").read_bytes():
                continue
            children = [
                int(child)
                for listing in Path(f"/proc/{pid}/task").glob("*/children")
                for child in listing.read_text().split()
            ]
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        found = pid
        # one chain of wrappers: what a wrapper started is the next candidate
        pending = children
    return found


@contextlib.contextmanager
def _policy_priority(root_pid: int, priority: int) -> Iterator[None]:
    pid = policy_host_pid(root_pid)
    if pid is None:
        yield
        return
    try:
        previous_policy = os.sched_getscheduler(pid)
        previous_param = os.sched_getparam(pid)
        os.sched_setscheduler(pid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (PermissionError, ProcessLookupError, OSError) as error:
        log.warning("event=no_realtime_priority_for_policy reason=%s", error)
        yield
        return
    try:
        yield
    finally:
        # it may have exited (or been killed) in the meantime
        with contextlib.suppress(ProcessLookupError, PermissionError, OSError):
            os.sched_setscheduler(pid, previous_policy, previous_param)


@contextlib.contextmanager
def realtime_priority(
    priority: int = LOOP_PRIORITY, policy_pid: int | None = None
) -> Iterator[bool]:
    """Run the calling thread with SCHED_FIFO inside the block; yields whether it took.

    With ``policy_pid`` (the policy process, or its sandbox wrapper) the policy host's
    main thread runs SCHED_FIFO at ``priority - 1`` inside the block too."""
    previous_policy = os.sched_getscheduler(0)
    previous_param = os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as error:
        log.warning("event=no_realtime_priority reason=%s", error)
        yield False
        return
    try:
        if policy_pid is None:
            yield True
        else:
            with _policy_priority(policy_pid, priority - 1):
                yield True
    finally:
        os.sched_setscheduler(0, previous_policy, previous_param)
