"""CPU placement of the control loop and the policy process on the fast clock.

On the fast clock the loop and the policy never run at the same time: the loop waits
while the policy thinks and the policy waits while the simulator steps. On one CPU a
hand-over is a plain context switch (~3 µs here); across CPUs every wake-up pays an
inter-processor interrupt (~30 µs each way on this VM), which would cost the policy
most of the 50 µs the wire protocol may add. So on the fast clock both are pinned to
one CPU. On the realtime clock they stay apart: there the robot must keep ticking
while the policy computes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator


def shared_cpu() -> int | None:
    """The CPU to share, or None when this process may only use one anyway."""
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if len(allowed) > 1 else None


def pin_in_child(cpu: int, then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A preexec_fn pinning the child (and all it starts) to ``cpu``, then ``then``."""

    def preexec() -> None:
        os.sched_setaffinity(0, {cpu})
        if then is not None:
            then()

    return preexec


@contextlib.contextmanager
def pinned(cpu: int | None) -> Iterator[None]:
    """Pin the calling thread to ``cpu`` inside the block (no-op for None)."""
    if cpu is None:
        yield
        return
    previous = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        yield
    finally:
        os.sched_setaffinity(0, previous)
