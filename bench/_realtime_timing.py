"""Where a realtime step's time goes: the policy's own compute and what the loop adds.

The benchmark policy (written into a temporary policy repository) busy-waits in
get_action and writes, per call, the perf_counter at its entry and return and the CPU
it ran on into a shared memory-mapped file. perf_counter is CLOCK_MONOTONIC, one clock
for all processes, so the loop's and the policy's timestamps compare directly.

Definitions, per step (all from the loop's ``sent`` = just before send_observation):

* policy compute: get_action entry -> return, measured inside the policy process;
* loop-added latency: the loop's recorded latency (sent -> the action seen by the
  loop) minus the policy compute. It is the observation's way there (the send, waking
  the policy, the host decoding it) plus the action's way back (the host encoding and
  writing it, the loop noticing it);
* observation path: sent -> get_action entry; action path: return -> seen.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: columns of the timing file: get_action entry, return (perf_counter s), CPU at return
_COLUMNS = 3

_POLICY_MODULE = '''
"""A busy policy that records its own compute time (bench/_realtime_timing.py)."""
import ctypes
import os
import time

import numpy as np

from trifinger_cluster.policy_interface.policy_base import PolicyBase

_BUSY_WAIT_S = float(os.environ["BENCH_BUSY_WAIT_S"])
_LIBC = ctypes.CDLL(None, use_errno=True)


class TimedBusyPolicy(PolicyBase):
    """Spins BENCH_BUSY_WAIT_S in get_action; logs entry/return/CPU per call."""

    def __init__(self, action_space, observation_space, episode_length):
        self._log = np.memmap(os.environ["BENCH_TIMING_FILE"], dtype=np.float64, mode="r+")
        self._log = self._log.reshape(-1, 3)
        self._call = 0

    def reset(self):
        self._call = 0

    def get_action(self, observation):
        entered = time.perf_counter()
        end = entered + _BUSY_WAIT_S
        while time.perf_counter() < end:
            pass
        row = self._log[self._call]
        row[2] = _LIBC.sched_getcpu()
        row[0] = entered
        self._call += 1
        action = np.zeros(9)
        row[1] = time.perf_counter()
        return action
'''

TIMED_POLICY = "bench_realtime_policies.policies.TimedBusyPolicy"
_LIBC = ctypes.CDLL(None, use_errno=True)


def current_cpu() -> int:
    return int(_LIBC.sched_getcpu())


class PolicyTimings:
    """The timing file and the policy repository that writes it."""

    def __init__(self, max_steps: int) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="trifinger-bench-rt-"))
        package = self.root / "bench_realtime_policies"
        package.mkdir()
        (package / "__init__.py").write_text("")
        (package / "policies.py").write_text(textwrap.dedent(_POLICY_MODULE))
        self.path = self.root / "timings.bin"
        self.max_steps = max_steps
        self.path.write_bytes(bytes(8 * _COLUMNS * max_steps))
        self._log = np.memmap(self.path, dtype=np.float64, mode="r+").reshape(-1, _COLUMNS)

    def env(self, busy_s: float) -> dict[str, str]:
        return dict(os.environ, BENCH_BUSY_WAIT_S=repr(busy_s), BENCH_TIMING_FILE=str(self.path))

    def clear(self) -> None:
        self._log[:] = 0.0

    def read(self, steps: int) -> np.ndarray:
        return np.array(self._log[:steps])


class SendTimes:
    """Wraps policy.send_observation (this instance) to record when each call started
    and returned, in perf_counter seconds."""

    def __init__(self, policy: Any) -> None:
        self.started: list[float] = []
        self.returned: list[float] = []
        original: Callable[..., None] = policy.send_observation

        def timed(*args: Any, **kwargs: Any) -> None:
            self.started.append(time.perf_counter())
            try:
                original(*args, **kwargs)
            finally:
                self.returned.append(time.perf_counter())

        policy.send_observation = timed

    def clear(self) -> None:
        self.started.clear()
        self.returned.clear()


@dataclass
class StepTimes:
    """Per-step figures of one episode, in milliseconds."""

    on_time: float
    late_hist: dict[int, int]
    compute_ms: np.ndarray
    added_ms: np.ndarray
    obs_path_ms: np.ndarray
    action_path_ms: np.ndarray
    send_ms: np.ndarray
    #: the observation's tick due (wall clock) -> its send started: the loop's own
    #: work between ticks (simulator step, observation, reward), charged to the budget
    obs_after_tick_ms: np.ndarray
    #: the action seen -> the tick that applies it on time was due (negative: late)
    slack_ms: np.ndarray
    same_cpu_fraction: float


def step_times(
    record: Any, timings: np.ndarray, sends: SendTimes, loop_cpu: int, paced: Any, delay: int
) -> StepTimes:
    n = len(record.late_ticks)
    sent = np.asarray(sends.started[:n])
    send_returned = np.asarray(sends.returned[:n])
    seen = sent + record.policy_latency_s
    entered, returned, cpu = timings[:n, 0], timings[:n, 1], timings[:n, 2]
    compute = returned - entered
    late = record.late_ticks
    tick_due = np.array([paced.due_time(int(t)) for t in record.t_obs])
    # the action is on time when seen before tick t_obs + delay + 1 is due
    deadline = np.array([paced.due_time(int(t) + delay + 1) for t in record.t_obs])
    values, counts = np.unique(late, return_counts=True)
    return StepTimes(
        on_time=float(np.mean(late == 0)),
        late_hist={int(v): int(c) for v, c in zip(values, counts, strict=True)},
        compute_ms=compute * 1e3,
        added_ms=(record.policy_latency_s - compute) * 1e3,
        obs_path_ms=(entered - sent) * 1e3,
        action_path_ms=(seen - returned) * 1e3,
        send_ms=(send_returned - sent) * 1e3,
        obs_after_tick_ms=(sent - tick_due) * 1e3,
        slack_ms=(deadline - seen) * 1e3,
        same_cpu_fraction=float(np.mean(cpu == loop_cpu)),
    )


class Steal:
    """CPU time the hypervisor gave to other guests while we ran (/proc/stat "steal"):
    a vCPU that is not running stalls even a SCHED_FIFO loop."""

    def __init__(self) -> None:
        self._start = self._read()
        self._wall = time.perf_counter()

    @staticmethod
    def _read() -> float:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")

    def report(self) -> str:
        steal = self._read() - self._start
        cpu_s = (time.perf_counter() - self._wall) * (os.cpu_count() or 1)
        return (
            f"hypervisor steal meanwhile: {steal:.1f} CPU-s ({steal / cpu_s * 100:.1f} % of "
            f"the vCPUs' time)"
        )


def p(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q))


def describe(times: StepTimes) -> list[str]:
    def row(name: str, v: np.ndarray) -> str:
        return f"  {name:<34} p50 {p(v, 50):7.3f}  p99 {p(v, 99):7.3f}  max {v.max():7.3f} ms"

    hist = ", ".join(f"{k}: {v}" for k, v in sorted(times.late_hist.items()))
    return [
        f"  steps on time (late_ticks == 0): {times.on_time * 100:.2f} %  (late_ticks {hist})",
        row("loop-added latency", times.added_ms),
        row("  observation path (sent->entry)", times.obs_path_ms),
        row("  action path (return->seen)", times.action_path_ms),
        row("  of which send_observation", times.send_ms),
        row("policy's own compute", times.compute_ms),
        row("observation tick due -> sent", times.obs_after_tick_ms),
        row("action seen -> its tick due (slack)", times.slack_ms),
        f"  policy ran on the loop's CPU in {times.same_cpu_fraction * 100:.0f} % of steps",
    ]
