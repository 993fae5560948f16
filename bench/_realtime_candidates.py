"""Ways the realtime clock could wait for the policy's action, and where the loop and
the policy could run: the candidates that bench/realtime_episode.py --candidates
compares, episode by episode in turn, on one policy process and one simulator.

``sleep-poll`` is the clock as it was: non-blocking looks at the pipe with
``time.sleep(0.0001)`` between them. The product clock is ``RealtimeClock`` itself.
Without ``anticipate`` the policy host waits for observations blocked, as it did.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

from trifinger_cluster.worker.control_loop import RealtimeClock
from trifinger_cluster.worker.policy_process import PolicyProcess


class SleepPollClock(RealtimeClock):
    """The clock before issue 14: sleep 0.1 ms between non-blocking looks."""

    def _look_until(self, policy: PolicyProcess, due_s: float) -> bool:
        while True:
            if policy.action_ready(0.0):
                return True
            remaining = due_s - time.perf_counter()
            if remaining <= 0:
                return False
            time.sleep(min(remaining, 0.0001))


class SelectClock(RealtimeClock):
    """Block on the pipe until the tick is due; no spin window."""

    def _look_until(self, policy: PolicyProcess, due_s: float) -> bool:
        return policy.action_ready(due_s - time.perf_counter())


class BusyPollClock(RealtimeClock):
    """Non-blocking looks without pause until the tick is due."""

    def _look_until(self, policy: PolicyProcess, due_s: float) -> bool:
        while time.perf_counter() < due_s:
            if policy.action_ready(0.0):
                return True
        return policy.action_ready(0.0)


CLOCKS: dict[str, type[RealtimeClock]] = {
    "sleep-poll": SleepPollClock,
    "select": SelectClock,
    "select+spin": RealtimeClock,
    "busy-poll": BusyPollClock,
}


@dataclass(frozen=True)
class Candidate:
    clock: str
    #: loop on the first allowed CPU, policy on the last
    pinned: bool = False
    #: the policy process under SCHED_FIFO just below the loop (the product's
    #: ``realtime_priority(policy_pid=...)``)
    policy_fifo: bool = False
    #: the policy process at nice -20 (SCHED_OTHER)
    policy_nice: bool = False
    #: the policy host looks for each observation without pause around its expected
    #: arrival (the product's policy_host.ObservationPace); off: it waits blocked
    anticipate: bool = False

    @property
    def name(self) -> str:
        extra = (
            (", pinned" if self.pinned else "")
            + (", policy FIFO" if self.policy_fifo else "")
            + (", policy nice -20" if self.policy_nice else "")
            + (", host anticipates" if self.anticipate else "")
        )
        return self.clock + extra


CANDIDATES = [
    Candidate("sleep-poll"),
    Candidate("select"),
    Candidate("select+spin"),
    Candidate("busy-poll"),
    Candidate("sleep-poll", pinned=True),
    Candidate("select+spin", pinned=True),
    Candidate("select+spin", policy_nice=True),
    Candidate("sleep-poll", policy_fifo=True),
    Candidate("select", policy_fifo=True),
    Candidate("select+spin", policy_fifo=True),
    Candidate("busy-poll", policy_fifo=True),
    Candidate("select+spin", pinned=True, policy_fifo=True),
    Candidate("sleep-poll", anticipate=True),
    Candidate("select+spin", policy_fifo=True, anticipate=True),
    Candidate("busy-poll", policy_fifo=True, anticipate=True),
]


@contextlib.contextmanager
def placed(candidate: Candidate, policy_pid: int) -> Iterator[None]:
    """Apply the candidate's CPU placement and policy niceness inside the block."""
    allowed = sorted(os.sched_getaffinity(0))
    policy_affinity = os.sched_getaffinity(policy_pid)
    policy_scheduler = os.sched_getscheduler(policy_pid)
    policy_param = os.sched_getparam(policy_pid)
    policy_niceness = os.getpriority(os.PRIO_PROCESS, policy_pid)
    try:
        if candidate.pinned and len(allowed) > 1:
            os.sched_setaffinity(0, {allowed[0]})
            os.sched_setaffinity(policy_pid, {allowed[-1]})
        if candidate.policy_nice:
            os.setpriority(os.PRIO_PROCESS, policy_pid, -20)
        yield
    finally:
        os.sched_setaffinity(0, set(allowed))
        with contextlib.suppress(ProcessLookupError):
            os.sched_setaffinity(policy_pid, policy_affinity)
            os.sched_setscheduler(policy_pid, policy_scheduler, policy_param)
            os.setpriority(os.PRIO_PROCESS, policy_pid, policy_niceness)
