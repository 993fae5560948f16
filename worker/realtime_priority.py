"""Real-time scheduling for the robot loop on the realtime clock.

A real robot's control loop runs with a real-time priority, so that neither the
policy nor anything else on the PC can delay a tick. We do the same when the OS lets
us (root or CAP_SYS_NICE); when it does not, the loop runs as before and says so.
The policy process is started before this is raised, so it keeps normal priority.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

log = logging.getLogger(__name__)

#: Low in the real-time range: above every normal process, below kernel threads.
LOOP_PRIORITY = 10


@contextlib.contextmanager
def realtime_priority(priority: int = LOOP_PRIORITY) -> Iterator[bool]:
    """Run the calling thread with SCHED_FIFO inside the block; yields whether it took."""
    previous_policy = os.sched_getscheduler(0)
    previous_param = os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as error:
        log.warning("event=no_realtime_priority reason=%s", error)
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, previous_policy, previous_param)
