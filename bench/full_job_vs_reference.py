"""A whole Push job against the reference evaluation, both as whole processes.

Ours: ``trifinger-worker run-local <zero-policy repo> --task push --clock fast
--episodes N`` (the CLI a user runs: start-up, policy process, N episodes with the
fingers' and the cube's resets between them, the self-test, the reports). Reference: the
reference's ``evaluate_sim push <ZeroPolicy> --n-episodes N`` (``_reference_evaluation.py``:
``Evaluation.evaluate`` on ``trifinger-cube-push-sim-expert-v0``, N episodes with its
own resets, no self-test). Repetitions alternate (ours, reference, ...); medians and
the ratio are reported, with our self-test's duration and parts from ``report.json``.

    python bench/full_job_vs_reference.py [--episodes 8] [--reps 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

VENV_BIN = Path(sys.executable).parent
#: the job's goal: no slower than the reference (self-test included)
TARGET_RATIO = 1.00


@dataclass
class Run:
    wall_s: float
    cpu_s: float
    peak_rss_mib: float
    output: str

    def reference_evaluate_s(self) -> float:
        """The reference's own ``Evaluation.evaluate`` seconds (without start-up)."""
        line = next(x for x in self.output.splitlines() if x.startswith("evaluate_s "))
        return float(line.split()[1])


def _run(command: list[str], env: dict[str, str]) -> Run:
    """One whole process; CPU and peak RSS of it and the children it waited for."""
    started = time.perf_counter()
    process = subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert process.stdout is not None
    output = process.stdout.read()
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - started
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        print(output[-4000:])
        raise SystemExit(f"{command[0]} exited with {process.returncode}")
    return Run(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, output)


def run_ours(root: Path, episodes: int, out: Path) -> tuple[Run, dict[str, Any]]:
    shutil.rmtree(out, ignore_errors=True)
    command = [
        str(VENV_BIN / "trifinger-worker"),
        "run-local",
        str(root),
        "--out",
        str(out),
        "--task",
        "push",
        "--clock",
        "fast",
        "--episodes",
        str(episodes),
    ]
    run = _run(command, dict(os.environ))
    report = json.loads((out / "report.json").read_text())
    if report["status"] != "succeeded" or report["episodes_completed"] != episodes:
        raise SystemExit(f"our job did not succeed: {report['status']}: {report['message']}")
    return run, report


def run_reference(root: Path, episodes: int) -> Run:
    command = [
        sys.executable,
        str(Path(__file__).resolve().parent / "_reference_evaluation.py"),
        _common.ZERO_POLICY,
        str(episodes),
    ]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    run = _run(command, env)
    if "Evaluation result" not in run.output:
        raise SystemExit("the reference printed no evaluation result:\n" + run.output[-2000:])
    return run


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _describe_self_test(report: dict[str, Any]) -> str:
    self_test = report["self_test"]
    parts = ", ".join(
        f"{p['name']} {p['duration_s']:.2f} s/{p['ticks']} ticks" for p in self_test["parts"]
    )
    return f"self-test {self_test['duration_s']:.2f} s ({parts})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per job (8: a Push job)")
    parser.add_argument("--reps", type=int, default=1, help="alternating repetitions of each")
    args = parser.parse_args()

    root = _common.make_policy_dir()
    scratch = Path(tempfile.mkdtemp(prefix="full-job-bench-"))
    ours: list[float] = []
    reference: list[float] = []
    cpu: dict[str, list[float]] = {"ours": [], "reference": []}
    peaks = {"ours": 0.0, "reference": 0.0}
    self_tests: list[float] = []
    load = _common.MachineLoad()
    children_before = _children_cpu_s()
    try:
        for rep in range(args.reps):
            run, report = run_ours(root, args.episodes, scratch / f"out-{rep}")
            ours.append(run.wall_s)
            cpu["ours"].append(run.cpu_s)
            peaks["ours"] = max(peaks["ours"], run.peak_rss_mib)
            self_tests.append(report["self_test"]["duration_s"])
            print(
                f"rep {rep}: ours      {run.wall_s:7.2f} s wall, {run.cpu_s:6.2f} CPU-s, "
                f"peak RSS {run.peak_rss_mib:.0f} MiB; {_describe_self_test(report)}",
                flush=True,
            )
            run = run_reference(root, args.episodes)
            reference.append(run.wall_s)
            cpu["reference"].append(run.cpu_s)
            peaks["reference"] = max(peaks["reference"], run.peak_rss_mib)
            print(
                f"rep {rep}: reference {run.wall_s:7.2f} s wall (Evaluation.evaluate "
                f"{run.reference_evaluate_s():.2f} s), {run.cpu_s:6.2f} CPU-s, "
                f"peak RSS {run.peak_rss_mib:.0f} MiB",
                flush=True,
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(load.report(_children_cpu_s() - children_before))
    m_ours, m_ref = statistics.median(ours), statistics.median(reference)
    ratio = m_ours / m_ref
    print()
    print(
        f"median ours (run-local, {args.episodes} Push episodes, self-test included): "
        f"{m_ours:.2f} s; of it the self-test {statistics.median(self_tests):.2f} s"
    )
    print(f"median reference (evaluate_sim, {args.episodes} episodes): {m_ref:.2f} s")
    print(
        f"ratio ours/reference: {ratio:.3f}  (target <= {TARGET_RATIO:.2f}: "
        f"{'MET' if ratio <= TARGET_RATIO else 'NOT MET'})"
    )
    c_ours, c_ref = statistics.median(cpu["ours"]), statistics.median(cpu["reference"])
    print(
        f"CPU-s (the process and its children; steadier than wall time on a shared "
        f"machine): ours {c_ours:.2f}, reference {c_ref:.2f}, ratio {c_ours / c_ref:.3f}"
    )
    print(
        f"peak RSS (wait4 ru_maxrss: the process or a child it waited for): ours "
        f"{peaks['ours']:.0f} MiB, reference {peaks['reference']:.0f} MiB"
    )
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
