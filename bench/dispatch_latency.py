"""Dispatch latency end to end, with real parts only: a real ``redis-server``, the real API
under uvicorn and the real dispatcher (threads of this process, as ``tests/live_cluster``
starts them), and N real ``trifinger-worker serve`` processes (Celery solo pool) on the
kinematic backend (no physics, no self-test), each job a ``file://`` git repository with
a zero policy and a short fast-clock episode (it still clones, builds and starts the
policy process in bubblewrap).

Per job: from the moment the ``POST /api/v1/jobs`` response is back in this process to the
``preparing`` state event (the worker claimed it: dispatcher round, Celery over Redis,
the claim through the API) and to the ``running`` event (fetch, build, policy start).
Event times are the server's own (``job_events.created_at``, same machine clock).

Phase "idle" (the target): a job is submitted only when a robot is idle (``GET
/api/v1/robots`` says so, nothing dispatched to it), at most one job per idle robot, so
no job waits for a robot. Phase "burst" (queueing, reported separately): ``--burst`` jobs
submitted at once to the N robots; their POST->preparing includes the wait for a robot.

The whole run is done twice, same load: polling only (``wakeups=False``, the baseline:
a job waits for the next dispatcher round) and with wake-ups (a round right after the
submit's commit, and after each job's end).

    python bench/dispatch_latency.py [--jobs 60] [--robots 4] [--burst 20]
        [--dispatch-interval 0.2] [--episode-length 10] [--no-baseline]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import _common
import live_cluster  # type: ignore[import-not-found]

from trifinger_cluster.server.models import JobEvent

TARGET_P99_S = 0.1


def _ts(moment: datetime) -> float:
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)
    return moment.timestamp()


def state_times(cluster: Any, job_ids: list[int]) -> dict[int, dict[str, float]]:
    """job id -> {state: first time (epoch s)} from the server's events."""
    wanted = set(job_ids)
    with cluster.db.read() as session:
        rows = session.execute(
            select(JobEvent.job_id, JobEvent.created_at, JobEvent.data)
            .where(JobEvent.kind == "state")
            .order_by(JobEvent.id)
        ).all()
    found: dict[int, dict[str, float]] = {}
    for job_id, created_at, data in rows:
        if job_id in wanted:
            found.setdefault(job_id, {}).setdefault(data["to"], _ts(created_at))
    return found


def summary(name: str, values: list[float]) -> str:
    a = np.asarray(values)
    return (
        f"{name:<24} n={a.size:<4} p50 {np.percentile(a, 50) * 1000:7.1f} ms   p99 "
        f"{np.percentile(a, 99) * 1000:7.1f} ms   max {a.max() * 1000:7.1f} ms   mean "
        f"{a.mean() * 1000:7.1f} ms"
    )


def idle_robots(cluster: Any) -> int:
    response = cluster.client(live_cluster.ADMIN).get("/api/v1/robots")
    response.raise_for_status()
    return sum(
        1 for r in response.json()["data"] if r["state"] == "idle" and r["current_job_id"] is None
    )


def wait_final(cluster: Any, job_ids: list[int], timeout: float) -> None:
    admin = cluster.client(live_cluster.ADMIN)
    pending = set(job_ids)
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline:
        response = admin.get("/api/v1/jobs", params={"limit": 500})
        states = {j["id"]: j["state"] for j in response.json()["data"]}
        for job_id in list(pending):
            state = states.get(job_id) or cluster.job(job_id, live_cluster.ADMIN)["state"]
            if state in live_cluster.FINAL:
                assert state == "succeeded", (job_id, cluster.job(job_id, live_cluster.ADMIN))
                pending.discard(job_id)
        time.sleep(0.2)
    assert not pending, f"jobs not finished: {sorted(pending)[:10]}"


@dataclass
class Side:
    """One run of the whole cluster: wake-ups on (this code) or off (polling only)."""

    wakeups: bool
    idle_ids: list[int] = field(default_factory=list)
    burst_ids: list[int] = field(default_factory=list)
    post_done: dict[int, float] = field(default_factory=dict)
    post_s: list[float] = field(default_factory=list)
    times: dict[int, dict[str, float]] = field(default_factory=dict)
    idle_wall: float = 0.0
    claims: int = 0
    tracked_s: float = 0.0
    rss: str = ""

    @property
    def name(self) -> str:
        return "wake-ups (this code)" if self.wakeups else "polling only (baseline)"

    def latencies(self, ids: list[int], state: str) -> list[float]:
        return [self.times[j][state] - self.post_done[j] for j in ids]


def run_side(folder: Path, args: argparse.Namespace, side: Side, load: Any) -> None:
    robots = [f"kin-{i}" for i in range(1, args.robots + 1)]
    with (
        live_cluster.RedisServer(folder / "redis") as redis,
        live_cluster.start_cluster(
            folder / "cluster",
            redis.url,
            robots=robots,
            users=["bench"],
            worker_env={"TRIFINGER_WORKER_ROBOT_BACKEND": "kinematic"},
            dispatch_interval_s=args.dispatch_interval,
            wakeups=side.wakeups,
            max_queued_jobs_per_user=100_000,
            max_running_jobs_per_user=1_000,
            heartbeat_timeout_s=30.0,
        ) as cluster,
    ):
        repo = live_cluster.make_policy_repo(folder / "repo")
        tracker = _common.MachineLoad()
        for worker in cluster.workers.values():
            tracker.track(worker.pid)
        assert redis.process is not None
        tracker.track(redis.process.pid)

        def submit() -> int:
            t0 = time.time()
            job_id: int = cluster.submit(repo, user="bench", episode_length=args.episode_length)
            side.post_done[job_id] = time.time()
            side.post_s.append(side.post_done[job_id] - t0)
            return job_id

        # one warm-up job per robot (first clone, first imports), not measured
        warm = [submit() for _ in robots]
        wait_final(cluster, warm, 300)
        side.post_s.clear()

        started = time.monotonic()
        while len(side.idle_ids) < args.jobs:
            free = idle_robots(cluster)
            # robots shown idle minus jobs submitted and not yet claimed
            claimed = state_times(cluster, side.idle_ids)
            unclaimed = sum(1 for j in side.idle_ids if "preparing" not in claimed.get(j, {}))
            in_flight = max(0, free - unclaimed)
            for _ in range(min(in_flight, args.jobs - len(side.idle_ids))):
                side.idle_ids.append(submit())
            time.sleep(0.05)
        wait_final(cluster, side.idle_ids, 600)
        side.idle_wall = time.monotonic() - started

        if args.burst:
            side.burst_ids = [submit() for _ in range(args.burst)]
            wait_final(cluster, side.burst_ids, 600)

        worker_rss = {name: _common.proc_peak_rss_mib(w.pid) for name, w in cluster.workers.items()}
        side.rss = (
            "workers (VmHWM) "
            + ", ".join(f"{n} {v:.0f} MiB" for n, v in worker_rss.items())
            + f"; redis-server {_common.proc_peak_rss_mib(redis.process.pid):.1f} MiB"
        )
        side.tracked_s = tracker.sample_tracked()
        side.times = state_times(cluster, side.idle_ids + side.burst_ids)
        side.claims = cluster.worker_log_text().count("event=claimed ")
        print(f"  {side.name}: {tracker.report(side.tracked_s)}")


def report(side: Side, args: argparse.Namespace) -> float:
    """Prints the side's figures; returns its POST -> preparing p99 (s)."""
    ids = side.idle_ids
    print(
        f"\n{side.name}: idle phase {len(ids)} jobs in {side.idle_wall:.1f} s "
        f"({len(ids) / side.idle_wall:.1f} jobs/s)"
    )
    prep = side.latencies(ids, "preparing")
    print(summary("POST -> preparing", prep))
    print(summary("POST -> running", side.latencies(ids, "running")))
    print(
        summary(
            "preparing -> running",
            [side.times[j]["running"] - side.times[j]["preparing"] for j in ids],
        )
    )
    print(summary("POST request itself", side.post_s))
    if side.burst_ids:
        print(
            f"burst phase (queueing included): {len(side.burst_ids)} jobs at once on "
            f"{args.robots} robots"
        )
        print(summary("POST -> preparing", side.latencies(side.burst_ids, "preparing")))
        print(summary("POST -> running", side.latencies(side.burst_ids, "running")))
    total = len(ids) + len(side.burst_ids) + args.robots
    print(f"claims in the worker logs: {side.claims} for {total} jobs (each claimed once)")
    print(f"peak RSS: {side.rss}")
    return float(np.percentile(prep, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=60, help="jobs in the idle phase")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--burst", type=int, default=20, help="jobs in the burst phase (0: none)")
    parser.add_argument("--dispatch-interval", type=float, default=0.2)
    parser.add_argument("--episode-length", type=int, default=10)
    parser.add_argument(
        "--no-baseline", action="store_true", help="skip the polling-only run (wakeups=False)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = parser.parse_args()

    folder = Path(tempfile.mkdtemp(prefix="trifinger-dispatch-latency-"))
    print(
        f"dispatch latency: {args.robots} robots (kinematic backend, real workers), "
        f"{args.jobs} jobs submitted to idle robots + {args.burst} in a burst, "
        f"episode_length {args.episode_length} (fast clock), dispatcher interval "
        f"{args.dispatch_interval:g} s, redis broker, SQLite, {os.cpu_count()} CPUs, load "
        f"average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; the same load twice: "
        "polling only (baseline, TRIFINGER_WAKEUPS=false), then with wake-ups"
    )
    load = _common.MachineLoad()
    sides = [Side(wakeups=True)] if args.no_baseline else [Side(False), Side(True)]
    try:
        for index, side in enumerate(sides):
            run_side(folder / f"side{index}", args, side, load)
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
        else:
            print(f"kept {folder}")
    p99s = [report(side, args) for side in sides]
    print(
        "\nPOST -> preparing p99 on an idle robot: "
        + "; ".join(f"{side.name} {1000 * p:.1f} ms" for side, p in zip(sides, p99s, strict=True))
    )
    print(
        f"target p99 <= {1000 * TARGET_P99_S:.0f} ms (wake-ups): "
        + ("MET" if p99s[-1] <= TARGET_P99_S else "NOT MET")
    )
    print(load.report(sum(side.tracked_s for side in sides)))
    _common.print_footer()


if __name__ == "__main__":
    main()
