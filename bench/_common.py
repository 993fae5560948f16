"""Shared helpers of the benchmarks (not a benchmark itself)."""

from __future__ import annotations

import atexit
import os
import resource
import shlex
import shutil
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_POLICY_MODULE = '''
"""Trivial policies for the benchmarks."""
import os
import time

import numpy as np

from trifinger_cluster.policy_interface.policy_base import PolicyBase

_BUSY_WAIT_S = float(os.environ.get("BENCH_BUSY_WAIT_S", "0"))


class ZeroPolicy(PolicyBase):
    """Returns zero torques."""

    def get_action(self, observation):
        return np.zeros(9)


class BusyWaitPolicy(PolicyBase):
    """Spins BENCH_BUSY_WAIT_S seconds in get_action, then returns zero torques."""

    def get_action(self, observation):
        end = time.perf_counter() + _BUSY_WAIT_S
        while time.perf_counter() < end:
            pass
        return np.zeros(9)
'''

ZERO_POLICY = "bench_policies.policies.ZeroPolicy"
BUSY_POLICY = "bench_policies.policies.BusyWaitPolicy"


def make_policy_dir() -> Path:
    """A temporary policy repository: trifinger.toml + package ``bench_policies``."""
    root = Path(tempfile.mkdtemp(prefix="trifinger-bench-"))
    atexit.register(shutil.rmtree, root, True)
    package = root / "bench_policies"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "policies.py").write_text(textwrap.dedent(_POLICY_MODULE))
    (root / "trifinger.toml").write_text(
        "[trifinger_rl_experiment]\n"
        'task = "push"\n'
        f'push_policy = "{ZERO_POLICY}"\n'
        f'lift_policy = "{ZERO_POLICY}"\n'
    )
    return root


def import_policies(root: Path):  # type: ignore[no-untyped-def]
    """The same policy module, imported in this process (for in-process baselines)."""
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import bench_policies.policies as policies  # type: ignore[import-not-found]

    return policies


def reproduce_command() -> str:
    return f"cd {REPO} && . .venv/bin/activate && python " + " ".join(
        shlex.quote(a) for a in sys.argv
    )


def proc_peak_rss_mib(pid: int) -> float:
    """Peak RSS (VmHWM) of a live process; read it before the process exits."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _machine_cpu_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    hz = os.sysconf("SC_CLK_TCK")
    idle = fields[3] + fields[4]  # idle + iowait
    total = sum(fields[:8])
    return (total - idle) / hz, total / hz


def process_cpu_s(pid: int) -> float:
    """utime + stime of a live process (seconds)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class MachineLoad:
    """How much CPU others used while we ran: machine busy time minus our own."""

    def __init__(self) -> None:
        self.start()

    def start(self) -> None:
        self._machine = _machine_cpu_s()
        self._wall = time.perf_counter()
        self._self = self._own_s()
        self._pids: dict[int, float] = {}

    def track(self, pid: int) -> None:
        self._pids[pid] = process_cpu_s(pid)

    def sample_tracked(self) -> float:
        """CPU seconds of the tracked processes since track(); call while alive."""
        return sum(process_cpu_s(pid) - t0 for pid, t0 in self._pids.items())

    @staticmethod
    def _own_s() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    def report(self, tracked_s: float = 0.0) -> str:
        busy1, _total1 = _machine_cpu_s()
        busy = busy1 - self._machine[0]
        wall = time.perf_counter() - self._wall
        ours = self._own_s() - self._self + tracked_s
        others = max(0.0, busy - ours)
        ncpu = os.cpu_count() or 1
        return (
            f"machine load over {wall:.1f} s: all CPUs busy {busy:.1f} CPU-s of "
            f"{wall * ncpu:.1f}; this benchmark {ours:.1f} CPU-s; other processes "
            f"{others:.1f} CPU-s ({others / wall:.2f} cores on average)"
        )


def print_footer() -> None:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(
        f"peak RSS: self {own / 1024:.1f} MiB (RUSAGE_SELF), children {children / 1024:.1f}"
        " MiB (RUSAGE_CHILDREN: largest waited-for child; Linux counts the parent's"
        " image at fork, so this is an upper bound)"
    )
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"reproduce: {reproduce_command()}")


def percentiles_us(values_ns, qs=(50, 99)):  # type: ignore[no-untyped-def]
    import numpy as np

    a = np.asarray(values_ns, dtype=np.float64) / 1000.0
    return {
        **{f"p{q}": float(np.percentile(a, q)) for q in qs},
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def time_sends(policy):  # type: ignore[no-untyped-def]
    """Wrap policy.send_observation (this instance only) to record how long each call
    blocks, in seconds. The loop's policy_latency_s starts *after* this call returns."""
    durations: list[float] = []
    original = policy.send_observation
    clock = time.perf_counter

    def timed(*args, **kwargs):  # type: ignore[no-untyped-def]
        t0 = clock()
        try:
            return original(*args, **kwargs)
        finally:
            durations.append(clock() - t0)

    policy.send_observation = timed
    return durations


def describe_sends(durations) -> str:  # type: ignore[no-untyped-def]
    import numpy as np

    if not durations:
        return "send_observation: no calls"
    a = np.asarray(durations) * 1e6
    return (
        f"send_observation blocked: p50 {np.percentile(a, 50):.1f} us, p99 "
        f"{np.percentile(a, 99):.1f} us, max {a.max():.1f} us; calls > 1 ms: "
        f"{int((a > 1000).sum())} of {a.size} (this time is NOT in policy_latency_s)"
    )
