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

from .process_tree import descendants


def shared_cpu() -> int | None:
    """The CPU to share, or None when this process may only use one anyway."""
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if len(allowed) > 1 else None


def background_cpus() -> set[int]:
    """The CPUs a background build may use: all allowed but the one the control loop
    and its policy share on the fast clock (:func:`shared_cpu`); all of
    them on a one-CPU machine, where idle priority alone keeps it out of the way."""
    allowed = os.sched_getaffinity(0)
    loop_cpu = shared_cpu()
    return allowed - {loop_cpu} if loop_cpu is not None else allowed


def pin_in_child(cpu: int | set[int], then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A preexec_fn pinning the child (and all it starts) to ``cpu`` (or to these CPUs),
    then ``then``."""
    cpus = {cpu} if isinstance(cpu, int) else set(cpu)

    def preexec() -> None:
        os.sched_setaffinity(0, cpus)
        if then is not None:
            then()

    return preexec


def pin_process_tree(pid: int, cpu: int) -> None:
    """Move ``pid`` and every process below it to ``cpu`` (a job claimed ahead whose
    policy started off the loop's CPU, once the robot is its). Best effort: a process
    that just ended is no error."""
    for process in descendants(pid):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(process, {cpu})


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
