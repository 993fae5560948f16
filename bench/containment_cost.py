"""Cost of the job containment (Issue 9): before (578dd86) vs after, alternating, one run.

Each round runs, as subprocesses and in alternating order, every variant of two
benchmarks; medians over the rounds are compared.

* wire round trip (``wire_roundtrip.py``, 139-float Lift observation, zero policy):
  before: the old script with ``--sandbox`` on the old code (a worktree of the commit
  before, imported through a shim, see below); after: the current script with
  ``--job-limits`` (sandboxed as the job's leased uid, inside its cgroup and capped
  workspace, from a job venv, as ``worker/repository_job.py`` runs a policy), and
  ``--sandbox`` (the current code, no job limits) to split code from containment.
* fast-clock Push episode (``fast_clock_episode.py --no-floor``, 750 steps, also the
  in-process reference simulator in the same run): before: the old script, whose policy
  process is *not* sandboxed (it has no such option); after: ``--job-limits``, and the
  default (unsandboxed, the current code).

The before side runs ``_before_side.py`` in the worktree with the shim on PYTHONPATH:
it runs the old script unchanged, and lets a sandboxed policy process import the same
old code. Without the worktree this script says how to make it. Needs root (the job
limits need it, as the worker does).

    python bench/containment_cost.py [--rounds 5] [--reps 1] [--steps 10000]
        [--only wire|episode] [--before /tmp/before] [--shim /tmp/before_pkg]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

BEFORE_COMMIT = "578dd86"
HERE = Path(__file__).resolve().parent
PYTHON = sys.executable


@dataclass(frozen=True)
class Variant:
    bench: str  # "wire" or "episode"
    side: str  # "before" or "after"
    label: str
    args: tuple[str, ...]


@dataclass
class Run:
    variant: Variant
    seconds: float
    figures: dict[str, float]
    #: per rep of the episode benchmark
    reps: dict[str, list[float]] = field(default_factory=dict)


def variants(steps: int, reps: int) -> list[Variant]:
    wire = ("bench/wire_roundtrip.py", "--steps", str(steps))
    episode = ("bench/fast_clock_episode.py", "--reps", str(reps), "--no-floor")
    return [
        Variant("wire", "before", "before, sandboxed", (*wire, "--sandbox")),
        Variant("wire", "after", "after, sandboxed, no job limits", (*wire, "--sandbox")),
        Variant("wire", "after", "after, job limits", (*wire, "--job-limits")),
        Variant("episode", "before", "before, NOT sandboxed", episode),
        Variant("episode", "after", "after, NOT sandboxed", episode),
        Variant("episode", "after", "after, job limits", (*episode, "--job-limits")),
    ]


def command(variant: Variant, before: Path, shim: Path) -> tuple[list[str], Path, dict[str, str]]:
    """argv, cwd and environment of one run."""
    env = dict(os.environ)
    if variant.side == "before":
        env["PYTHONPATH"] = str(shim)
        return [PYTHON, str(HERE / "_before_side.py"), *variant.args], before, env
    env.pop("PYTHONPATH", None)
    return [PYTHON, *variant.args], _common.REPO, env


def shell_line(argv: list[str], cwd: Path, env: dict[str, str]) -> str:
    prefix = f"PYTHONPATH={shlex.quote(env['PYTHONPATH'])} " if "PYTHONPATH" in env else ""
    return f"cd {shlex.quote(str(cwd))} && {prefix}" + " ".join(shlex.quote(a) for a in argv)


_NUM = r"([-\d.]+)"
_WIRE = {
    "p50": rf"^wire round trip \(ours\)\s+p50\s+{_NUM} us\s+p99\s+{_NUM} us",
    "overhead": rf"^overhead ours - in-process: p50 {_NUM} us, p99 {_NUM} us",
    "bare": rf"^bare pipe round trip \(floor\)\s+p50\s+{_NUM} us\s+p99\s+{_NUM} us",
    "code": rf"^protocol code, one process\s+p50\s+{_NUM} us\s+p99\s+{_NUM} us",
}
_REP = re.compile(
    rf"^rep \d+: (ours|reference\+flat|reference\(dict\))\s+{_NUM} s .*everything else {_NUM} s"
)
_LATENCY = re.compile(
    rf"^rep \d+: ours policy latency .* p50 {_NUM} us, p99 {_NUM} us, sum {_NUM} s"
)
_OTHERS = re.compile(rf"other processes {_NUM} CPU-s \({_NUM} cores on average\)")
_SELF_RSS = re.compile(rf"^peak RSS: self {_NUM} MiB")
_POLICY_RSS = re.compile(rf"\((python[\d.]*)\) peak RSS \(VmHWM\): {_NUM} MiB")
_PLAIN_POLICY_RSS = re.compile(rf"^policy process peak RSS \(VmHWM\): {_NUM} MiB$")
_CGROUP_PEAK = re.compile(rf"^job cgroup memory peak: {_NUM} MiB")
_THROTTLED = re.compile(r"^job cgroup CPU bandwidth: (\d+) of (\d+) periods throttled")


def parse(variant: Variant, text: str) -> tuple[dict[str, float], dict[str, list[float]]]:
    figures: dict[str, float] = {}
    keys = ("ours", "ref", "ours_rest", "latency_p50", "latency_sum")
    reps: dict[str, list[float]] = {key: [] for key in keys}
    for line in text.splitlines():
        for key, pattern in _WIRE.items():
            m = re.match(pattern, line)
            if m:
                figures[f"{key}_p50"], figures[f"{key}_p99"] = float(m[1]), float(m[2])
        if m := _REP.match(line):
            if m[1] == "ours":
                reps["ours"].append(float(m[2]))
                reps["ours_rest"].append(float(m[3]))
            elif m[1] == "reference+flat":
                reps["ref"].append(float(m[2]))
        if m := _LATENCY.match(line):  # the current script only
            reps["latency_p50"].append(float(m[1]))
            reps["latency_sum"].append(float(m[3]))
        if m := _OTHERS.search(line):
            # the episode script prints one line; the wire script one for its measurement
            figures["others_cores"] = float(m[2])
        if m := _SELF_RSS.match(line):
            figures["self_rss"] = float(m[1])
        if m := _POLICY_RSS.search(line):
            figures["policy_rss"] = float(m[2])
        if (m := _PLAIN_POLICY_RSS.match(line)) and "policy_rss" not in figures:
            figures["policy_rss"] = float(m[1])  # unsandboxed: the policy process itself
        if m := _CGROUP_PEAK.match(line):
            figures["cgroup_peak"] = float(m[1])
        if m := _THROTTLED.match(line):
            figures["throttled"], figures["periods"] = float(m[1]), float(m[2])
    wanted = "p50_p50" if variant.bench == "wire" else None
    if (wanted and wanted not in figures) or (variant.bench == "episode" and not reps["ours"]):
        raise RuntimeError(f"no figures in the output of {variant.label}:\n{text[-3000:]}")
    return figures, reps


def run_one(variant: Variant, before: Path, shim: Path, log: Path) -> Run:
    argv, cwd, env = command(variant, before, shim)
    started = time.perf_counter()
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - started
    with log.open("a") as handle:
        handle.write(f"\n===== {variant.bench}: {variant.label}\n$ {shell_line(argv, cwd, env)}\n")
        handle.write(done.stdout)
        handle.write(done.stderr[-4000:] if done.returncode else "")
    if done.returncode != 0:
        raise RuntimeError(
            f"{variant.label} failed (exit {done.returncode}):\n{done.stdout[-2000:]}"
            f"\n{done.stderr[-3000:]}"
        )
    figures, reps = parse(variant, done.stdout)
    return Run(variant, seconds, figures, reps)


def describe_tree(path: Path) -> str:
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(path), *args], capture_output=True, text=True, check=False
        ).stdout.strip()

    dirty = git("status", "--short", "--", "worker", "policy_interface", "bench").splitlines()
    state = f", uncommitted: {', '.join(d.split()[-1] for d in dirty)}" if dirty else ", clean"
    return f"{path} at {git('rev-parse', '--short', 'HEAD')}{state}"


def how_to_make_worktree(before: Path, shim: Path) -> str:
    pkg = shim / "trifinger_cluster"
    links = "; ".join(
        f"ln -s {before}/{name} {pkg}/{name}"
        for name in ("client", "policy_interface", "server", "worker")
    )
    return (
        f"the before side needs a worktree of {BEFORE_COMMIT} at {before} and an import shim "
        f"at {shim}; make them with:\n"
        f"  git -C {_common.REPO} worktree add {before} {BEFORE_COMMIT}\n"
        f"  mkdir -p {pkg} && touch {pkg}/__init__.py && {links}\n"
        f"check: cd {before} && PYTHONPATH={shim} {PYTHON} -c "
        '"import trifinger_cluster.worker.job as j; print(j.__file__)"  '
        f"(must print {pkg}/worker/job.py)"
    )


def med(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def summarize(runs: list[Run], order: list[Variant]) -> None:
    by: dict[Variant, list[Run]] = {v: [r for r in runs if r.variant == v] for v in order}

    def fig(v: Variant, key: str) -> list[float]:
        return [r.figures[key] for r in by[v] if key in r.figures]

    def others(v: Variant) -> str:
        values = fig(v, "others_cores")
        return "/".join(f"{x:.2f}" for x in values) if values else "?"

    def rss(v: Variant) -> str:
        parts = [f"bench {max(fig(v, 'self_rss'), default=float('nan')):.0f} MiB"]
        if fig(v, "policy_rss"):
            parts.append(f"policy python {max(fig(v, 'policy_rss')):.1f} MiB")
        if fig(v, "cgroup_peak"):
            parts.append(f"job cgroup {max(fig(v, 'cgroup_peak')):.1f} MiB")
        return ", ".join(parts)

    wire = [v for v in order if v.bench == "wire"]
    if wire:
        print("\n=== wire round trip, 139-float Lift observation (medians over rounds)")
    for v in wire:
        print(
            f"{v.label:34s} p50 {med(fig(v, 'p50_p50')):6.1f} us  p99 {med(fig(v, 'p50_p99')):6.1f}"
            f" us  overhead p99 {med(fig(v, 'overhead_p99')):6.1f} us | code, one process p50 "
            f"{med(fig(v, 'code_p50')):5.1f} us | bare pipe p50 {med(fig(v, 'bare_p50')):4.1f} us"
            f" | other processes (cores) {others(v)}"
        )
        throttled = fig(v, "throttled")
        print(
            f"{'':34s} peak RSS: {rss(v)}"
            + (
                f"; CPU-bandwidth throttled periods {int(sum(throttled))} of "
                f"{int(sum(fig(v, 'periods')))}"
                if throttled
                else ""
            )
        )
    if len(wire) == 3:
        base, middle, limits = (med(fig(v, "p50_p50")) for v in wire)
        b99, m99, l99 = (med(fig(v, "p50_p99")) for v in wire)
        print(
            f"ratio after (job limits) / before: p50 {limits / base:.3f}, p99 {l99 / b99:.3f}; "
            f"after (job limits) / after (no limits): p50 {limits / middle:.3f}, "
            f"p99 {l99 / m99:.3f}"
        )

    episode = [v for v in order if v.bench == "episode"]
    if episode:
        print("\n=== fast-clock Push episode, 750 steps (medians over all reps of all rounds)")
    stats: dict[Variant, tuple[float, float, float]] = {}
    for v in episode:
        ours = [x for r in by[v] for x in r.reps["ours"]]
        rest = [x for r in by[v] for x in r.reps["ours_rest"]]
        ratios = [o / f for r in by[v] for o, f in zip(r.reps["ours"], r.reps["ref"], strict=True)]
        physics = [o - r for o, r in zip(ours, rest, strict=True)]
        stats[v] = (med(ours), med(rest), med(ratios))
        print(
            f"{v.label:34s} ours {med(ours):6.3f} s (n={len(ours)}; "
            f"{', '.join(f'{x:.3f}' for x in ours)})  outside stepSimulation {med(rest):.3f} s  "
            f"ours/reference+flat {med(ratios):.3f} | other processes (cores) {others(v)}"
        )
        # the same 15,000 ticks in the loop process in every variant, untouched by the
        # policy's containment: how much it moves is this machine's own noise
        print(
            f"{'':34s} of which stepSimulation {med(physics):.3f} s "
            f"({', '.join(f'{x:.3f}' for x in physics)})"
        )
        latency = [x for r in by[v] for x in r.reps["latency_p50"]]
        if latency:
            total = [x for r in by[v] for x in r.reps["latency_sum"]]
            print(
                f"{'':34s} policy latency per step p50 {med(latency):.1f} us, per episode "
                f"{med(total):.3f} s (printed by the current script only)"
            )
        print(f"{'':34s} peak RSS: {rss(v)}")
    if len(episode) == 3:
        (b, b_rest, b_ratio), (m, m_rest, _), (a, a_rest, a_ratio) = (stats[v] for v in episode)
        print(
            f"ratio after (job limits) / before: episode {a / b:.3f} "
            f"({(a - b) / 750 * 1e6:+.0f} us per step), outside stepSimulation "
            f"{a_rest / b_rest:.3f}, ours/reference {a_ratio / b_ratio:.3f}; "
            f"after (job limits) / after (not sandboxed): episode {a / m:.3f}, "
            f"outside stepSimulation {a_rest / m_rest:.3f}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--reps", type=int, default=1, help="episodes per episode run")
    parser.add_argument("--steps", type=int, default=10_000, help="round trips per wire run")
    parser.add_argument("--only", choices=("wire", "episode"))
    parser.add_argument("--before", type=Path, default=Path("/tmp/before"))
    parser.add_argument("--shim", type=Path, default=Path("/tmp/before_pkg"))
    parser.add_argument("--log", type=Path, default=Path("/tmp/containment_cost.log"))
    args = parser.parse_args()
    before, shim = args.before.resolve(), args.shim.resolve()

    if (
        not (before / "bench" / "wire_roundtrip.py").is_file()
        or not (shim / "trifinger_cluster" / "worker").is_dir()
    ):
        print(how_to_make_worktree(before, shim))
        return 2
    if os.geteuid() != 0:
        print("the job limits need root (per-job uids, cgroups, capped mounts), as the worker")
        return 2

    order = [v for v in variants(args.steps, args.reps) if args.only in (None, v.bench)]
    print(f"before: {describe_tree(before)} (imported through {shim})")
    print(f"after : {describe_tree(_common.REPO)}")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start")
    print(f"full output of every run: {args.log}")
    args.log.write_text("")
    load = _common.MachineLoad()
    runs: list[Run] = []
    for round_index in range(args.rounds):
        # alternate the order, so that no variant always runs first or last
        for variant in order if round_index % 2 == 0 else order[::-1]:
            run = run_one(variant, before, shim, args.log)
            runs.append(run)
            main_figure = (
                f"p50 {run.figures['p50_p50']:.1f} us, p99 {run.figures['p50_p99']:.1f} us"
                if variant.bench == "wire"
                else "ours " + ", ".join(f"{x:.3f} s" for x in run.reps["ours"])
            )
            print(
                f"round {round_index}: {variant.bench:7s} {variant.label:32s} {main_figure}"
                f"  (other processes {run.figures.get('others_cores', float('nan')):.2f} cores;"
                f" run took {run.seconds:.0f} s)",
                flush=True,
            )
    summarize(runs, order)

    print("\nreproduce one run of each variant:")
    for variant in order:
        argv, cwd, env = command(variant, before, shim)
        print(f"  {variant.bench}, {variant.label}: {shell_line(argv, cwd, env)}")
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(load.report(children.ru_utime + children.ru_stime))
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
