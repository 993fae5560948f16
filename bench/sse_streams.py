"""Job event streams at scale: N concurrent ``GET /api/v1/jobs/{id}/events`` streams on
the real app under uvicorn (1 worker process, SQLite), while a robot reports progress of
its running jobs through the internal API at a steady rate. Measures, over the window:
the CPU of the server process (in cores), and per delivered event the latency from the
moment its progress ``POST`` was sent to its receipt on a stream.

The streams are raw asyncio sockets (a hand-written HTTP/1.1 request, the SSE lines
scanned for ``id:`` and the progress step): httpx would cost more client CPU per
connection than the server spends. The same load runs twice on one database: first
served by the code of ``--baseline-commit`` (default: before the broadcast, when each
stream polled the database every 0.25 s), then by this code.

    python bench/sse_streams.py [--streams 200] [--jobs 20] [--rate 10] [--seconds 15]
    python bench/sse_streams.py --streams 1000          # the issue's figure
    python bench/sse_streams.py --baseline-commit none  # this code only
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import insert, select

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
import _sse_old_code
from api_throughput import PEPPER, ApiServer, create_tables, make_robots, make_users

from trifinger_cluster.policy_interface.protocol.names import API_PREFIX, JobStatus
from trifinger_cluster.server import auth
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.models import Job, JobEvent, Robot, utcnow

GOAL_CORES = 1.0
GOAL_LATENCY_S = 0.1


@dataclass
class World:
    url: str
    #: job id -> its owner's token
    jobs: dict[int, str]
    robot_token: str


def fill(url: str, n_jobs: int, n_users: int) -> World:
    """Users, one robot, ``n_jobs`` running jobs on it (one ``running`` event each)."""
    create_tables(url)
    db = Database(url)
    tokens = make_users(db, n_users, prefix="sse-user")
    (robot_id,) = make_robots(db, 1)
    owners = list(tokens)
    now = utcnow()
    with db.write() as session:
        rows = [
            {
                "user_id": owners[i % len(owners)],
                "state": JobStatus.RUNNING,
                "task": "push",
                "repository": "https://github.com/example/policy.git",
                "ref": "main",
                "n_episodes": 8,
                "episode_length": 1000,
                "clock": "fast",
                "robot_id": robot_id,
                "attempt": 1,
                "wall_time_s": 3600.0,
                "excluded_robot_ids": [],
                "created_at": now,
                "queued_at": now,
                "started_at": now,
            }
            for i in range(n_jobs)
        ]
        session.execute(insert(Job), rows)
        jobs: dict[int, int] = {j: u for j, u in session.execute(select(Job.id, Job.user_id))}
        session.execute(
            insert(JobEvent),
            [{"job_id": j, "kind": "state", "data": {"to": "running"}} for j in jobs],
        )
        robot = session.get(Robot, robot_id)
        assert robot is not None
        robot_token = auth.issue_robot_token(session, robot, PEPPER)
    db.dispose()
    return World(url, {j: tokens[u] for j, u in jobs.items()}, robot_token)


@dataclass
class Receipts:
    #: step number -> receipt times (monotonic), one per stream that got it
    times: dict[int, list[float]] = field(default_factory=dict)
    connected: int = 0
    failed: int = 0


async def _stream(host: str, port: int, job_id: int, token: str, receipts: Receipts) -> None:
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError:
        receipts.failed += 1
        return
    writer.write(
        (
            f"GET {API_PREFIX}/jobs/{job_id}/events HTTP/1.1\r\nHost: {host}\r\n"
            f"Authorization: Bearer {token}\r\nAccept: text/event-stream\r\n\r\n"
        ).encode()
    )
    await writer.drain()
    try:
        status = await reader.readline()
        if b" 200 " not in status:
            receipts.failed += 1
            return
        receipts.connected += 1
        while True:
            line = await reader.readline()
            if not line:
                return
            # progress events carry the step that the load generator numbered them by
            at = line.find(b'"step":')
            if at >= 0 and line.startswith(b"data:"):
                end = line.find(b",", at)
                step = int(line[at + 7 : end])
                receipts.times.setdefault(step, []).append(time.monotonic())
    except (OSError, ValueError, asyncio.CancelledError):
        return
    finally:
        writer.close()


@dataclass
class Run:
    label: str
    streams: int
    connected: int
    failed: int
    events: int
    expected: int
    latencies: list[float]
    after_answer: list[float]
    server_cores: float
    server_cpu_idle_cores: float
    rss_mib: float


async def _measure(server: ApiServer, world: World, args: argparse.Namespace, label: str) -> Run:
    host, port = "127.0.0.1", server.port
    receipts = Receipts()
    job_ids = list(world.jobs)
    tasks = []
    streams_of: dict[int, int] = {}
    for i in range(args.streams):
        job_id = job_ids[i % len(job_ids)]
        streams_of[job_id] = streams_of.get(job_id, 0) + 1
        tasks.append(asyncio.create_task(_stream(host, port, job_id, world.jobs[job_id], receipts)))
        if i % 50 == 49:
            await asyncio.sleep(0.05)  # no SYN flood: the accept backlog is finite
    deadline = time.monotonic() + 60
    while receipts.connected + receipts.failed < args.streams and time.monotonic() < deadline:
        await asyncio.sleep(0.1)
    await asyncio.sleep(1.0)
    # idle: streams open, nothing happens
    cpu0, t0 = _common.process_cpu_s(server.pid), time.monotonic()
    await asyncio.sleep(args.idle_seconds)
    idle_cores = (_common.process_cpu_s(server.pid) - cpu0) / (time.monotonic() - t0)
    sent: dict[int, float] = {}
    #: when the POST's answer was back: its commit is done (a stream may be told sooner)
    answered: dict[int, float] = {}
    expected = 0
    headers = {"Authorization": f"Bearer {world.robot_token}"}
    post_errors = 0

    async def post(client: httpx.AsyncClient, step: int, job_id: int) -> None:
        nonlocal post_errors
        sent[step] = time.monotonic()
        try:
            response = await client.post(
                f"{API_PREFIX}/internal/jobs/{job_id}/progress",
                json={"episode": 1, "step": step, "episode_length": 1000},
            )
            response.raise_for_status()
        except httpx.HTTPError:
            post_errors += 1
            return
        answered[step] = time.monotonic()

    async with httpx.AsyncClient(base_url=server.base_url, headers=headers, timeout=60.0) as client:
        cpu0, t0 = _common.process_cpu_s(server.pid), time.monotonic()
        n = int(args.rate * args.seconds)
        posts = []
        for step in range(1, n + 1):
            # open loop: a slow server does not slow the reports down
            await asyncio.sleep(max(0.0, t0 + step / args.rate - time.monotonic()))
            job_id = job_ids[step % len(job_ids)]
            posts.append(asyncio.create_task(post(client, step, job_id)))
            expected += streams_of.get(job_id, 0)
        await asyncio.gather(*posts)
        await asyncio.sleep(1.0)  # the last events arrive
        cores = (_common.process_cpu_s(server.pid) - cpu0) / (time.monotonic() - t0)
    rss = _common.proc_peak_rss_mib(server.pid)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    latencies = [t - sent[s] for s, ts in receipts.times.items() if s in sent for t in ts]
    after_answer = [
        t - answered[s] for s, ts in receipts.times.items() if s in answered for t in ts
    ]
    if post_errors:
        print(f"  {label}: {post_errors} progress reports failed (timeout or error)")
    return Run(
        label,
        args.streams,
        receipts.connected,
        receipts.failed,
        len(latencies),
        expected,
        latencies,
        after_answer,
        cores,
        idle_cores,
        rss,
    )


def run(world: World, workdir: Path, args: argparse.Namespace, old_code: str | None) -> Run:
    label = "this code" if old_code is None else f"baseline {args.baseline_commit}"
    server = ApiServer(world.url, workdir, old_code)
    try:
        return asyncio.run(_measure(server, world, args, label))
    finally:
        server.stop()


def report(result: Run) -> None:
    lat = np.asarray(result.latencies or [np.nan]) * 1000
    answer = np.asarray(result.after_answer or [np.nan]) * 1000
    print(
        f"{result.label}: {result.connected}/{result.streams} streams connected "
        f"({result.failed} refused); events delivered {result.events} of {result.expected}; "
        f"latency POST sent -> received p50 {np.percentile(lat, 50):.1f} ms, p99 "
        f"{np.percentile(lat, 99):.1f} ms, max {np.max(lat):.1f} ms (after the POST's answer: p50 "
        f"{np.percentile(answer, 50):.1f} ms, p99 {np.percentile(answer, 99):.1f} ms); server CPU "
        f"{result.server_cores:.2f} cores under load, {result.server_cpu_idle_cores:.2f} cores "
        f"with the streams idle; server peak RSS {result.rss_mib:.0f} MiB"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--streams", type=int, default=200)
    parser.add_argument("--jobs", type=int, default=20, help="running jobs the streams watch")
    parser.add_argument("--users", type=int, default=10)
    parser.add_argument("--rate", type=float, default=10.0, help="progress reports per second")
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--idle-seconds", type=float, default=5.0)
    parser.add_argument("--baseline-commit", default=_sse_old_code.BEFORE_WAKEUPS)
    args = parser.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 4 * args.streams + 256)), hard))
    load = _common.MachineLoad()
    print(
        f"sse_streams: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, "
        f"{os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
        f"{args.streams} streams on {args.jobs} running jobs of {args.users} users, "
        f"{args.rate:g} progress reports/s for {args.seconds:g} s (each reaches "
        f"{args.streams / args.jobs:g} streams), SQLite"
    )
    results = []
    with tempfile.TemporaryDirectory(prefix="trifinger-bench-sse-") as tmp:
        folder = Path(tmp)
        sides: list[str | None] = [None]
        if args.baseline_commit != "none":
            sides.insert(0, _sse_old_code.pythonpath(args.baseline_commit))
        for index, old_code in enumerate(sides):
            # a fresh database per side: the same starting point
            world = fill(f"sqlite:///{folder / f'sse{index}.db'}", args.jobs, args.users)
            tracker = _common.MachineLoad()
            result = run(world, folder / f"server{index}", args, old_code)
            results.append(result)
            report(result)
            print(f"  {tracker.report()} (the server's CPU above is not counted as ours)")
    now = results[-1]
    lat99 = float(np.percentile(now.latencies, 99)) if now.latencies else float("inf")
    met = now.server_cores < GOAL_CORES and lat99 <= GOAL_LATENCY_S and now.events == now.expected
    print(
        json.dumps(
            {
                r.label: {
                    "server_cores": round(r.server_cores, 3),
                    "idle_cores": round(r.server_cpu_idle_cores, 3),
                    "p99_ms": round(1000 * float(np.percentile(r.latencies, 99)), 1)
                    if r.latencies
                    else None,
                    "delivered": f"{r.events}/{r.expected}",
                }
                for r in results
            }
        )
    )
    print(
        f"goal: {args.streams} streams cost < {GOAL_CORES:g} core and updates arrive in <= "
        f"{1000 * GOAL_LATENCY_S:.0f} ms (p99), all delivered: {'MET' if met else 'NOT MET'}"
    )
    print(load.report())
    _common.print_footer()


if __name__ == "__main__":
    main()
