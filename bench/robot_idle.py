"""Robot idle time between queued jobs: 10 jobs from 3 users on 2 robots, a TorchScript
policy (1 MB model), each job a different commit (so only a prefetch, not an earlier
job's build, can warm the build cache). A real local cluster: redis-server, the API
under uvicorn, the dispatcher, two real ``trifinger-worker serve`` processes on the
fast clock with short episodes, self-test included.

The gap, per robot, between one job and the next it runs: from the previous job's
``report.json`` uploaded (``event=artifact_uploaded name=report.json`` in the worker's
log) to the next job's first progress report (``event=job_first_progress``, logged at
the first episode's step 50 at the latest: an upper bound of its first action). Printed
as p50 and max in one run for three modes: prefetch and claim ahead off (the baseline),
prefetch only, and both (the default: the next job claimed during the last episode,
its policy started before the robot is handed over).

    python bench/robot_idle.py [--jobs 10] [--episode-length 300]
"""

from __future__ import annotations

import argparse
import itertools
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import _common
from job_startup import make_torchscript
from live_cluster import RedisServer, start_cluster

USERS = ("alice", "bob", "carol")
ROBOTS = ("r1", "r2")
ADMIN = "admin"
_CELERY_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}): ")
_JOB = re.compile(r"job=(\d+)")


def _git(repo: Path, *args: str) -> str:
    done = subprocess.run(
        ["git", "-c", "user.email=b@e", "-c", "user.name=bench", *args],
        cwd=repo,
        check=True,
        capture_output=True,
        text=True,
    )
    return done.stdout.strip()


def branch_per_job(repo: Path, n: int, tag: str) -> list[str]:
    """``n`` branches, each one commit on top of main: every job builds anew."""
    branches = []
    for i in range(n):
        name = f"{tag}-{i}"
        _git(repo, "checkout", "-q", "-b", name, "main")
        (repo / "JOB").write_text(f"{tag} {i}\n")
        _git(repo, "add", "JOB")
        _git(repo, "commit", "-q", "-m", name)
        branches.append(name)
    _git(repo, "checkout", "-q", "main")
    return branches


def _log_time(line: str) -> float | None:
    match = _CELERY_TIME.match(line)
    if match is None:
        return None
    return datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


#: the worker's log events of one job's start, in order, and what the gap's parts are
MARKS = (
    ("claimed", "event=claimed "),
    ("claimed", "event=claimed_ahead "),
    ("handed_over", "event=robot_handed_over "),
    ("running", "state=running"),
    ("first_progress", "event=job_first_progress"),
)
PARTS = (
    ("report.json -> claimed (dispatch, delivery, claim; < 0: ahead)", "uploaded", "claimed"),
    ("claimed -> running (fetch/build or cache, policy process ready)", "claimed", "running"),
    ("report.json -> robot handed over (claim ahead only)", "uploaded", "handed_over"),
    ("running -> first progress (warm-up, reset, first 50 steps)", "running", "first_progress"),
)
#: name -> worker settings of each mode, in the order they run
MODES = {
    "baseline: prefetch and claim ahead off": {"PREFETCH": "false", "CLAIM_AHEAD": "false"},
    "prefetch only": {"PREFETCH": "true", "CLAIM_AHEAD": "false"},
    "prefetch and claim ahead (default)": {"PREFETCH": "true", "CLAIM_AHEAD": "true"},
}


def robot_timeline(log_text: str) -> list[dict[str, float]]:
    """Per job, in the order the robot ran them: when each mark happened (epoch s), and
    ``hit`` 1.0 when the job started from the build cache."""
    jobs: dict[int, dict[str, float]] = {}
    order: list[int] = []
    for line in log_text.splitlines():
        job_match = _JOB.search(line)
        stamp = _log_time(line)
        if job_match is None or stamp is None:
            continue
        job = int(job_match.group(1))
        marks = jobs.setdefault(job, {"job": float(job)})
        if "event=job_first_progress" in line:
            stamp = float(line.rsplit("t=", 1)[1].split()[0])  # to the ms, not the log's
            order.append(job)
        if "event=artifact_uploaded" in line and "name=report.json" in line:
            marks["uploaded"] = stamp
        for name, needle in MARKS:
            if needle in line:
                marks.setdefault(name, stamp)
    return [jobs[job] for job in order]


def cache_hits(log_text: str) -> int:
    return log_text.count("event=build_cache_hit")


def gaps(timeline: list[dict[str, float]]) -> list[dict[str, float]]:
    """Per pair of jobs in a row: the gap and its parts (seconds)."""
    found = []
    for previous, following in itertools.pairwise(timeline):
        marks = {**following, "uploaded": previous.get("uploaded", float("nan"))}
        gap = {"gap": marks["first_progress"] - marks["uploaded"]}
        for label, start, end in PARTS:
            gap[label] = marks.get(end, float("nan")) - marks.get(start, float("nan"))
        found.append(gap)
    return found


def run_mode(
    folder: Path, repo: Path, tag: str, settings: dict[str, str], n_jobs: int, episode_length: int
) -> dict[str, object]:
    refs = branch_per_job(repo, n_jobs, tag)
    env = {f"TRIFINGER_WORKER_{name}": value for name, value in settings.items()}
    load = _common.MachineLoad()
    started = time.perf_counter()
    with (
        RedisServer(folder / "redis") as redis,
        start_cluster(
            folder, redis.url, robots=ROBOTS, users=USERS, worker_env=env, job_wall_time_s=600.0
        ) as cluster,
    ):
        for pid in (w.pid for w in cluster.workers.values()):
            load.track(pid)
        # all queued at once, users in turn (fair share serves them in turn too)
        jobs = [
            cluster.submit(
                f"file://{repo}",
                user=USERS[i % len(USERS)],
                ref=ref,
                episode_length=episode_length,
            )
            for i, ref in enumerate(refs)
        ]
        states = [
            cluster.wait_state(job, {"succeeded"}, timeout=900, user=ADMIN)["state"] for job in jobs
        ]
        workers_cpu = load.sample_tracked()
        texts = {robot: cluster.worker_log_text(robot) for robot in ROBOTS}
        per_robot = {robot: robot_timeline(text) for robot, text in texts.items()}
        hits = sum(cache_hits(text) for text in texts.values())
        ahead = sum(text.count("event=robot_handed_over") for text in texts.values())
        prefetched = sum(text.count("event=prefetched") for text in texts.values())
        awaited = sum(text.count("event=prefetch_awaited") for text in texts.values())
    wall = time.perf_counter() - started
    all_gaps = [g for timeline in per_robot.values() for g in gaps(timeline)]
    return {
        "states": states,
        "per_robot": per_robot,
        "gaps": all_gaps,
        "wall_s": wall,
        "hits": hits,
        "prefetched": prefetched,
        "awaited": awaited,
        "ahead": ahead,
        "load": load.report(workers_cpu),
    }


def _describe(name: str, result: dict[str, object]) -> None:
    found = result["gaps"]
    assert isinstance(found, list)
    print(
        f"{name}: {len(found)} gaps, whole run {result['wall_s']:.1f} s, "
        f"{result['hits']} jobs started from the build cache; {result['prefetched']} prefetch "
        f"builds ended, {result['awaited']} awaited by their robot; {result['ahead']} "
        "claimed ahead and handed over"
    )
    if found:
        values = [g["gap"] for g in found]
        print(
            f"  idle gap report.json -> next first action: p50 {statistics.median(values):.2f} s,"
            f" max {max(values):.2f} s  (each: {', '.join(f'{g:.2f}' for g in values)})"
        )
        for label, _, _ in PARTS:
            part = [g[label] for g in found if g[label] == g[label]]  # not NaN
            if part:
                print(f"    {label}: p50 {statistics.median(part):.2f} s, max {max(part):.2f} s")
    per_robot = result["per_robot"]
    assert isinstance(per_robot, dict)
    runs = [
        marks["uploaded"] - marks["first_progress"]
        for timeline in per_robot.values()
        for marks in timeline
        if "uploaded" in marks
    ]
    if runs:
        print(
            f"  each job's own run, first progress -> report.json uploaded: p50 "
            f"{statistics.median(runs):.2f} s, max {max(runs):.2f} s"
        )
    for robot, timeline in per_robot.items():
        print(f"  {robot} ran jobs {[int(marks['job']) for marks in timeline]}")
    print(f"  {result['load']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=10)
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument(
        "--modes",
        type=int,
        nargs="*",
        default=list(range(len(MODES))),
        help="which modes to run, by index (default: all, in order)",
    )
    parser.add_argument("--keep", type=Path, help="copy the workers' logs into this folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-idle-") as tmp:
        root = Path(tmp)
        repo, _class_path, model_bytes = make_torchscript(root)
        print(
            f"{args.jobs} jobs of {len(USERS)} users on {len(ROBOTS)} robots, TorchScript policy "
            f"({model_bytes / 1e6:.2f} MB model), 1 episode of {args.episode_length} steps, "
            "fast clock, self-test on; each job its own commit"
        )
        for index, (name, settings) in enumerate(MODES.items()):
            if index not in args.modes:
                continue
            tag = f"mode{index}"
            result = run_mode(root / tag, repo, tag, settings, args.jobs, args.episode_length)
            _describe(name, result)
            if args.keep is not None:
                args.keep.mkdir(parents=True, exist_ok=True)
                for log_file in (root / tag).rglob("worker-*.log"):
                    shutil.copy(log_file, args.keep / f"{tag}-{log_file.name}")
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
