"""Shared helpers of the benchmarks (not a benchmark itself)."""

from __future__ import annotations

import os
import resource
import shlex
import sys
import tempfile
import textwrap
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


def print_footer() -> None:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(f"peak RSS: self {own / 1024:.1f} MiB (RUSAGE_SELF), children {children / 1024:.1f}"
          " MiB (RUSAGE_CHILDREN: largest waited-for child; Linux counts the parent's"
          " image at fork, so this is an upper bound)")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"reproduce: {reproduce_command()}")


def percentiles_us(values_ns, qs=(50, 99)):  # type: ignore[no-untyped-def]
    import numpy as np

    a = np.asarray(values_ns, dtype=np.float64) / 1000.0
    return {**{f"p{q}": float(np.percentile(a, q)) for q in qs}, "max": float(a.max()),
            "mean": float(a.mean())}
