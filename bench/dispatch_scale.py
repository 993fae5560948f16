"""Dispatcher at scale: 100 robots, 10,000 queued jobs from 50 users with Zipf-like
(uneven) demand, all submitted before dispatch starts. Loop: ``Dispatcher(db, settings,
send=record).run_once()``, then every dispatched job is claimed and finished, until the
queue is empty.

The robots are rows with fresh heartbeats. "Trivial kinematic backend" here means robots
that finish a job the moment they claim it: each robot's worker is simulated in-process
by calling the server's own services, one write transaction per API call a real worker
would make: ``robots.claim``, ``robots.report_state(RUNNING)``,
``robots.report_state(SUCCEEDED)``; plus ``robots.heartbeat`` for every robot every 5 s
(the reaper would otherwise take them offline). No HTTP, no Celery: ``send`` records.

    python bench/dispatch_scale.py [--robots 100] [--jobs 10000] [--users 50] [--zipf 1.0]
    python bench/dispatch_scale.py --database postgresql
    python bench/dispatch_scale.py --max-running 100      # no per-user running cap in effect

Fairness: Jain's index J(x) = (sum x)^2 / (n * sum x^2) over the users' served jobs in the
window where every user still has queued work: the first K = users x min(demand)
dispatches (with perfect turn-taking every user gets exactly min(demand) of them). Also
over the longer window up to the dispatch at which the first user runs out, and, over the
whole run, the minimum after any dispatch round of J over served_i / fair_i, where fair_i
is user i's max-min fair share (water-filling of the jobs dispatched so far over the
demands).
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path

import numpy as np
from sqlalchemy import func, select

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
from api_throughput import (
    PEPPER,
    Backend,
    analyze,
    bulk_insert_jobs,
    create_tables,
    job_row,
    make_robots,
    make_users,
)

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import robots as robot_service
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import Assignment
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.models import Job, Robot, utcnow
from trifinger_cluster.server.settings import ServerSettings

HEARTBEAT_EVERY_S = 5.0


def zipf_demand(n_users: int, total: int, s: float) -> list[int]:
    """Counts proportional to 1/rank^s, summing to ``total`` (largest remainders), >= 1."""
    weights = np.array([1.0 / (rank**s) for rank in range(1, n_users + 1)])
    raw = weights / weights.sum() * total
    counts = np.maximum(1, np.floor(raw).astype(int))
    for i in np.argsort(-(raw - np.floor(raw)))[: total - counts.sum()]:
        counts[i] += 1
    return [int(c) for c in counts]


def jain(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(x.sum() ** 2 / (len(x) * (x**2).sum())) if (x**2).sum() else 1.0


def water_fill(demand: np.ndarray, total: int) -> np.ndarray:
    """Max-min fair allocation of ``total`` over ``demand``."""
    alloc = np.zeros(len(demand))
    remaining = float(total)
    active = np.ones(len(demand), dtype=bool)
    while remaining > 1e-9 and active.any():
        share = remaining / active.sum()
        capped = active & (demand - alloc <= share)
        if capped.any():
            remaining -= (demand[capped] - alloc[capped]).sum()
            alloc[capped] = demand[capped]
            active &= ~capped
        else:
            alloc[active] += share
            remaining = 0
    return alloc


def setup(url: str, n_users: int, n_robots: int, n_jobs: int, s: float, seed: int):  # type: ignore[no-untyped-def]
    rng = random.Random(seed)
    create_tables(url)
    db = Database(url)
    tokens = make_users(db, n_users, prefix="zipf-user")
    user_ids = sorted(tokens)
    make_robots(db, n_robots)
    demand = dict(zip(user_ids, zipf_demand(n_users, n_jobs, s), strict=True))
    owners = [u for u in user_ids for _ in range(demand[u])]
    rng.shuffle(owners)  # submissions interleaved in time, all before dispatch starts
    start = utcnow() - timedelta(hours=1)
    step = timedelta(hours=1) / max(1, n_jobs)
    rows = [job_row(u, JobStatus.QUEUED, start + i * step, None, rng) for i, u in enumerate(owners)]
    bulk_insert_jobs(db, rows)
    analyze(db)
    with db.read() as session:
        owner_of = dict(session.execute(select(Job.id, Job.user_id)).all())
        robot_ids = dict(session.execute(select(Robot.name, Robot.id)).all())
    return db, demand, owner_of, robot_ids


def finish(db: Database, robot_id: int, job_id: int, settings: ServerSettings) -> None:
    """What a kinematic worker that finishes at once would report, one transaction per call."""
    with db.write() as session:
        robot_service.claim(session, session.get(Robot, robot_id), job_id)
    with db.write() as session:
        robot_service.report_state(
            session,
            session.get(Robot, robot_id),
            job_id,
            JobStatus.RUNNING,
            None,
            None,
            None,
            settings,
        )
    with db.write() as session:
        robot_service.report_state(
            session,
            session.get(Robot, robot_id),
            job_id,
            JobStatus.SUCCEEDED,
            None,
            "0" * 40,
            {"reward": 0.0},
            settings,
        )


def heartbeats(db: Database, robot_ids: list[int]) -> None:
    for robot_id in robot_ids:
        with db.write() as session:
            robot_service.heartbeat(session, session.get(Robot, robot_id))


def run(backend: Backend, args: argparse.Namespace) -> dict[str, float]:
    url = backend.new_url(f"dispatch_{args.max_running or 'default'}_{os.getpid()}")
    t_setup = time.perf_counter()
    db, demand, owner_of, robot_ids = setup(
        url, args.users, args.robots, args.jobs, args.zipf, args.seed
    )
    t_setup = time.perf_counter() - t_setup
    settings_kwargs = {"database_url": url, "token_pepper": PEPPER}
    if args.max_running is not None:
        settings_kwargs["max_running_jobs_per_user"] = args.max_running
    settings = ServerSettings(**settings_kwargs)
    d = sorted(demand.values(), reverse=True)
    print(
        f"\nsetup: {args.robots} robots (idle, fresh heartbeats), {args.jobs:,} queued jobs of "
        f"{args.users} users, demand ~ 1/rank^{args.zipf}: largest {d[:5]}, smallest {d[-5:]}; "
        f"in {t_setup:.1f} s (bulk insert)"
    )
    print(
        f"settings: max_running_jobs_per_user={settings.max_running_jobs_per_user}"
        f"{'' if args.max_running is not None else ' (server default)'}, heartbeat_timeout_s="
        f"{settings.heartbeat_timeout_s}"
    )

    sent: list[Assignment] = []
    dispatcher = Dispatcher(db, settings, send=sent.append)
    robots_all = list(robot_ids.values())
    run_once_s: list[float] = []
    per_round: list[int] = []
    finish_s = heartbeat_s = 0.0
    order: list[int] = []  # user of each dispatch, in dispatch order
    round_ends: list[int] = []
    load = _common.MachineLoad()
    t0 = last_hb = time.perf_counter()
    while True:
        if time.perf_counter() - last_hb >= HEARTBEAT_EVERY_S:
            t = time.perf_counter()
            heartbeats(db, robots_all)
            heartbeat_s += time.perf_counter() - t
            last_hb = time.perf_counter()
        t = time.perf_counter()
        assignments = dispatcher.run_once()
        run_once_s.append(time.perf_counter() - t)
        if not assignments:
            break
        per_round.append(len(assignments))
        order.extend(owner_of[a.job_id] for a in assignments)
        round_ends.append(len(order))
        t = time.perf_counter()
        for a in assignments:
            finish(db, robot_ids[a.robot_name], a.job_id, settings)
        finish_s += time.perf_counter() - t
    wall = time.perf_counter() - t0
    with db.read() as session:
        left = session.scalar(select(func.count()).where(Job.state == JobStatus.QUEUED))
        done = session.scalar(select(func.count()).where(Job.state == JobStatus.SUCCEEDED))
    db.dispose()

    n = len(order)
    ro = np.asarray(run_once_s) * 1000
    print(
        f"result: {n:,} jobs dispatched in {len(per_round)} rounds (+1 empty final round), "
        f"{done:,} succeeded, {left} still queued, {len(sent)} sends recorded, duplicates "
        f"{n - len(set(a.job_id for a in sent))}"
    )
    print(
        f"end to end: {wall:.2f} s = {n / wall:.1f} jobs/s (dispatch + claim + 2 state reports "
        f"per job + heartbeats)"
    )
    print(
        f"  run_once: total {ro.sum() / 1000:.2f} s ({100 * ro.sum() / 1000 / wall:.0f} % of "
        f"wall) = {ro.sum() * 1000 / max(1, n):.0f} us per dispatched job; per call p50 "
        f"{np.percentile(ro, 50):.1f} ms, p99 {np.percentile(ro, 99):.1f} ms, max {ro.max():.1f} "
        f"ms; first call {ro[0]:.1f} ms ({per_round[0] if per_round else 0} assignments)"
    )
    print(
        f"  worker calls (claim + RUNNING + SUCCEEDED, 3 transactions): {finish_s:.2f} s = "
        f"{finish_s * 1e6 / max(1, n):.0f} us per job; heartbeats {heartbeat_s:.2f} s"
    )
    full = sum(1 for k in per_round if k == args.robots)
    print(
        f"  robot utilisation: {n / (len(per_round) * args.robots):.1%} of robot-rounds; "
        f"{full} of {len(per_round)} rounds used all {args.robots} robots"
        + (
            " (in the others, the users with work left were at the per-user running cap)"
            if full < len(per_round)
            else ""
        )
    )

    # -- fairness --
    users = sorted(demand)
    idx = {u: i for i, u in enumerate(users)}
    dem = np.array([demand[u] for u in users], dtype=float)
    k = int(len(users) * dem.min())
    served_k = np.bincount([idx[u] for u in order[:k]], minlength=len(users))
    j_k = jain(served_k)
    # the first user to run out: its last job's position in the dispatch order
    served_run = np.zeros(len(users))
    first_out = n
    for pos, u in enumerate(order):
        served_run[idx[u]] += 1
        if served_run[idx[u]] == demand[u]:
            first_out = pos + 1
            break
    served_out = np.bincount([idx[u] for u in order[:first_out]], minlength=len(users))
    j_out = jain(served_out)
    served = np.zeros(len(users))
    worst, worst_at, last = 1.0, 0, 0
    for end in round_ends:
        for u in order[last:end]:
            served[idx[u]] += 1
        last = end
        if end < len(users):
            continue  # fewer dispatches than users so far: someone must be waiting
        fair = water_fill(dem, end)
        j = jain(served / fair)
        if j < worst:
            worst, worst_at = j, end
    print(
        f"fairness: window K = users x min(demand) = {len(users)} x {int(dem.min())} = {k} first "
        f"dispatches: served per user min {served_k.min()}, max {served_k.max()}; "
        f"Jain = {j_k:.4f} (target >= 0.95: {'MET' if j_k >= 0.95 else 'NOT MET'})"
    )
    print(
        f"  up to the dispatch where the first user ran out ({first_out}): served min "
        f"{served_out.min()}, max {served_out.max()}, Jain = {j_out:.4f}"
    )
    print(
        f"  whole run, after every round (from {len(users)} dispatches on), J(served / "
        f"max-min fair share): min {worst:.4f} "
        f"(after {worst_at} dispatches)"
    )
    top = Counter(order[:k]).most_common(3)
    print(f"  most served users in the window: {[(f'user {u}', c) for u, c in top]}")
    print(f"  {load.report()}")
    return {"jobs_s": n / wall, "jain": j_k}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--database", choices=("sqlite", "postgresql"), default="sqlite")
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=10_000)
    parser.add_argument("--users", type=int, default=50)
    parser.add_argument("--zipf", type=float, default=1.0, help="demand ~ 1/rank^s")
    parser.add_argument(
        "--max-running",
        type=int,
        default=None,
        help="max_running_jobs_per_user (default: server's)",
    )
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    print(
        f"dispatch_scale: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, "
        f"{os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    print(
        "robots: simulated in-process: each dispatched job is claimed and finished at once by "
        "calling robots.claim + robots.report_state(RUNNING) + robots.report_state(SUCCEEDED) "
        "(the server's own services, one transaction each), i.e. a trivial kinematic backend; "
        "send= records the assignments (no Celery)"
    )
    try:
        backend = Backend(args.database)
    except RuntimeError as error:
        print(f"SKIPPED: {error}")
        _common.print_footer()
        return
    try:
        print(f"database: {backend.describe()}")
        run(backend, args)
    finally:
        backend.close()
    _common.print_footer()


if __name__ == "__main__":
    main()
