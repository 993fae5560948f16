"""API throughput: the real FastAPI app under uvicorn (1 worker process, 127.0.0.1),
a database filled with N jobs of 50 users, an open-loop load of ``GET /api/v1/jobs/{id}``
(each request with the owner's token, random ids of that user's own jobs), then a
closed-loop ``POST /api/v1/jobs`` load (a few concurrent clients, one user each).
Prints the query plans of the queries behind GET /jobs/{id} and of the dispatcher.

    python bench/api_throughput.py [--jobs 10000] [--rate 200] [--seconds 20]
    python bench/api_throughput.py --sweep                  # 1k / 10k / 100k jobs, one table
    python bench/api_throughput.py --database postgresql    # throwaway server (tests/pg.py)
    python bench/api_throughput.py --baseline-commit none   # no baseline run of older code

The GET load runs twice on the same database: first served by the code of
``--baseline-commit`` (default: the code before issue 14's changes, from a git worktree
under /tmp), then by this code; both are printed side by side.

The load generator (httpx.AsyncClient, keep-alive) runs in this process and shares the
2 CPUs with the server: its own CPU time is printed. Latency is measured from the
*scheduled* send time of each request (open loop: a slow server does not slow the
generator down, so queueing delay is counted, no coordinated omission), and also from
the moment the request was actually handed to httpx.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import os
import random
import re
import secrets
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import event, insert, select, text

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
import _sse_old_code

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import auth
from trifinger_cluster.server import jobs as job_service
from trifinger_cluster.server import robots as robot_service
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import assign, unclaimed
from trifinger_cluster.server.models import Base, Job, Robot, RobotState, Role, utcnow
from trifinger_cluster.server.settings import ServerSettings

#: random per run (the server refuses a known pepper; tokens live as long as the run)
PEPPER = secrets.token_urlsafe(32)
N_USERS = 50
#: Tables this big get a warning when a plan scans them; the others have a few rows.
BIG_TABLES = ("jobs", "job_events", "artifacts")

# -- databases ------------------------------------------------------------------------------


def load_pg_helpers() -> tuple[Any, str | None]:
    """tests/pg.py, imported by path; (None, reason) when it or PostgreSQL is missing."""
    path = _common.REPO / "tests" / "pg.py"
    if not path.exists():
        return None, f"{path} not found"
    if str(path.parent) not in sys.path:
        sys.path.append(str(path.parent))  # its own helpers (served_app) live beside it
    spec = importlib.util.spec_from_file_location("_bench_tests_pg", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        module.find_postgres_bin()
    except Exception as error:  # PostgresNotInstalled, missing psycopg, ...
        return None, f"{type(error).__name__}: {error}"
    return module, None


class Backend:
    """Fresh, empty databases of one kind: SQLite files in a temp dir, or databases on one
    throwaway PostgreSQL server."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.tmp = Path(tempfile.mkdtemp(prefix="trifinger-bench-db-"))
        self.server: Any = None
        if kind == "postgresql":
            pg, reason = load_pg_helpers()
            if pg is None:
                raise RuntimeError(f"PostgreSQL mode unavailable: {reason}")
            self.server = pg.PostgresServer()

    def describe(self) -> str:
        if self.server is None:
            import sqlite3

            return f"SQLite {sqlite3.sqlite_version} (file in {self.tmp}, WAL, synchronous=NORMAL)"
        version = self.server.execute("SHOW server_version")[0][0]
        return (
            f"PostgreSQL {version} (throwaway server from tests/pg.py on 127.0.0.1:"
            f"{self.server.port}; fsync=off, synchronous_commit=off, full_page_writes=off)"
        )

    def new_url(self, tag: str) -> str:
        if self.server is None:
            return f"sqlite:///{self.tmp / (tag + '.db')}"
        return self.server.create_database(f"bench_{tag}")

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        import shutil

        shutil.rmtree(self.tmp, ignore_errors=True)


def create_tables(url: str) -> str:
    try:
        from trifinger_cluster.server.migrate import upgrade
    except ImportError:
        db = Database(url)
        Base.metadata.create_all(db.engine)
        db.dispose()
        return "Base.metadata.create_all"
    upgrade(url)
    return "migrate.upgrade (alembic head)"


def analyze(db: Database) -> None:
    """PostgreSQL: ANALYZE after the bulk load (autovacuum would do it within a minute).
    SQLite: nothing; the server never runs ANALYZE there, so plans use the defaults."""
    if db.engine.dialect.name == "postgresql":
        with db.engine.connect() as connection:
            connection.execute(text("ANALYZE"))
            connection.commit()


def job_row(
    user_id: int,
    state: JobStatus,
    created: Any,
    robot_id: int | None,
    rng: random.Random,
) -> dict[str, Any]:
    """One ``jobs`` row with every column given (no ORM defaults in a bulk insert)."""
    finished = state not in (JobStatus.QUEUED,)
    return {
        "user_id": user_id,
        "state": state,
        "task": "push",
        "repository": f"https://github.com/bench-user-{user_id:02d}/policy.git",
        "ref": "main",
        "commit": "0123456789abcdef0123456789abcdef01234567" if finished else None,
        "n_episodes": 1,
        "episode_length": None,
        "clock": "realtime",
        "requested_robot_id": None,
        "robot_id": robot_id if finished else None,
        "excluded_robot_ids": [],
        "dispatched_at": created if finished else None,
        "evaluation_id": None,
        "attempt": 1,
        "host_errors": 0,
        "cancel_requested": False,
        "progress_episode": 1 if finished else 0,
        "progress_step": 750 if finished else 0,
        "progress_episode_length": 750 if finished else 0,
        "error": "policy raised" if state is JobStatus.FAILED else None,
        "results_summary": {"reward": round(rng.uniform(-500, 0), 3)} if finished else None,
        "created_at": created,
        "queued_at": created,
        "started_at": created + timedelta(seconds=5) if finished else None,
        "finished_at": created + timedelta(seconds=20) if finished else None,
        "state_changed_at": created + timedelta(seconds=20) if finished else created,
        "wall_time_s": 3600.0,
    }


def bulk_insert_jobs(db: Database, rows: list[dict[str, Any]], chunk: int = 5000) -> None:
    with db.write() as session:
        for start in range(0, len(rows), chunk):
            session.execute(insert(Job), rows[start : start + chunk])


def make_users(db: Database, n_users: int, prefix: str = "bench-user") -> dict[int, str]:
    """Researchers with one API token each: {user_id: token}."""
    with db.write() as session:
        users = [
            auth.create_user(session, f"{prefix}-{i:02d}", Role.RESEARCHER) for i in range(n_users)
        ]
        return {u.id: auth.issue_user_token(session, u, PEPPER) for u in users}


def make_robots(db: Database, n_robots: int, state: RobotState = RobotState.IDLE) -> list[int]:
    now = utcnow()
    with db.write() as session:
        session.execute(
            insert(Robot),
            [
                {
                    "name": f"bench-robot-{i:03d}",
                    "backend": "kinematic",
                    "state": state,
                    "state_reason": None,
                    "state_changed_at": now,
                    "state_changed_by": "bench",
                    "last_heartbeat_at": now,
                    "current_job_id": None,
                }
                for i in range(n_robots)
            ],
        )
        return list(session.scalars(select(Robot.id).order_by(Robot.id)).all())


@dataclass
class Fixture:
    url: str
    tokens: dict[int, str]
    #: user_id -> [(job_id, state)]
    jobs: dict[int, list[tuple[int, JobStatus]]]
    n_jobs: int
    n_queued: int
    fill_s: float
    schema: str


def fill_api_db(url: str, n_jobs: int, queued_per_user: int, seed: int) -> Fixture:
    """50 users; ``queued_per_user`` queued jobs each (the queue is bounded by the quota,
    so it does not grow with the history), the rest finished (85 % succeeded, 10 % failed,
    5 % cancelled), owners drawn uniformly, created over the past 60 days."""
    rng = random.Random(seed)
    t0 = time.perf_counter()
    schema = create_tables(url)
    db = Database(url)
    tokens = make_users(db, N_USERS)
    robot_ids = make_robots(db, 10)
    user_ids = sorted(tokens)
    n_queued = min(n_jobs, queued_per_user * N_USERS)
    n_finished = n_jobs - n_queued
    start = utcnow() - timedelta(days=60)
    step = timedelta(days=60) / max(1, n_jobs)
    rows = []
    for i in range(n_finished):
        r = rng.random()
        state = (
            JobStatus.SUCCEEDED
            if r < 0.85
            else JobStatus.FAILED
            if r < 0.95
            else JobStatus.CANCELLED
        )
        rows.append(
            job_row(rng.choice(user_ids), state, start + i * step, rng.choice(robot_ids), rng)
        )
    for i in range(n_queued):  # the newest jobs: queued_per_user per user, interleaved
        created = start + (n_finished + i) * step
        rows.append(job_row(user_ids[i % N_USERS], JobStatus.QUEUED, created, None, rng))
    bulk_insert_jobs(db, rows)
    analyze(db)
    jobs: dict[int, list[tuple[int, JobStatus]]] = {u: [] for u in user_ids}
    with db.read() as session:
        for job_id, user_id, state in session.execute(select(Job.id, Job.user_id, Job.state)):
            jobs[user_id].append((job_id, state))
    db.dispose()
    return Fixture(url, tokens, jobs, n_jobs, n_queued, time.perf_counter() - t0, schema)


# -- the server -----------------------------------------------------------------------------

_LAUNCHER = """
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.settings import ServerSettings

app = create_app(ServerSettings())
"""


class ApiServer:
    """uvicorn in a subprocess: 1 worker process, 127.0.0.1, settings from TRIFINGER_*."""

    def __init__(self, url: str, workdir: Path, old_code: str | None = None) -> None:
        """``old_code``: an import shim (bench/_sse_old_code.py) to run an older server."""
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "bench_launcher.py").write_text(_LAUNCHER)
        self.port = _free_port()
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([*([old_code] if old_code else []), str(workdir)]),
            "TRIFINGER_DATABASE_URL": url,
            "TRIFINGER_TOKEN_PEPPER": PEPPER,
            "TRIFINGER_ARTIFACT_DIR": str(workdir / "artifacts"),
            "TRIFINGER_BROKER_URL": f"sqla+sqlite:///{workdir / 'broker.db'}",
            "TRIFINGER_MAX_QUEUED_JOBS_PER_USER": "1000000",
        }
        self.command = [
            sys.executable,
            "-m",
            "uvicorn",
            "bench_launcher:app",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
            "--log-level",
            "warning",
            "--no-access-log",
            # above the client's idle gaps: no race between a reused connection and its close
            "--timeout-keep-alive",
            "60",
        ]
        self.log_path = workdir / "uvicorn.log"
        self.log = open(self.log_path, "wb")  # noqa: SIM115
        self.process = subprocess.Popen(
            self.command, cwd=workdir, env=env, stdout=self.log, stderr=subprocess.STDOUT
        )
        self.base_url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"uvicorn exited:\n{self.log_path.read_text()}")
            try:
                if httpx.get(self.base_url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("uvicorn did not become ready in 60 s")

    @property
    def pid(self) -> int:
        return self.process.pid

    def stop(self) -> tuple[float, float]:
        """Stops the server; returns its peak RSS (MiB) and its CPU seconds."""
        rss = _common.proc_peak_rss_mib(self.pid)
        cpu = _common.process_cpu_s(self.pid)
        self.process.terminate()
        try:
            self.process.wait(15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log.close()
        return rss, cpu


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# -- load -----------------------------------------------------------------------------------


@dataclass
class LoadResult:
    sent: int
    ok: int
    errors: dict[str, int]
    #: seconds, from the scheduled send time
    latency: list[float]
    #: seconds, from the actual hand-over to httpx
    service: list[float]
    #: state of the requested job, per ok request
    kinds: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    server_cpu_s: float = 0.0
    client_cpu_s: float = 0.0

    @property
    def rate(self) -> float:
        return self.ok / self.wall_s if self.wall_s else 0.0


def _ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = np.asarray(values) * 1000
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def _cpu_self() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def _get_open_loop(
    base_url: str,
    fixture: Fixture,
    rate: float,
    seconds: float,
    seed: int,
    server_pid: int,
    warmup_s: float,
    connections: int,
    path: str | None = None,
) -> LoadResult:
    """GET each owner's jobs at ``rate``; with ``path``, that route instead (unauthenticated,
    the framework's floor: uvicorn, routing, the thread hop, JSON, no database)."""
    rng = random.Random(seed)
    users = sorted(fixture.jobs)
    # Few connections: httpx's pool costs CPU per open connection (1.5 ms of client CPU per
    # request with 8, 4.5 ms with 100, measured here), and one uvicorn worker serves them
    # in turn anyway. Requests beyond them wait in the pool; that wait is in the latency.
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    gate = asyncio.Semaphore(connections)
    result = LoadResult(0, 0, {}, [], [])
    loop = asyncio.get_running_loop()

    async def one(client: httpx.AsyncClient, at: float, record: bool) -> None:
        user = rng.choice(users)
        job_id, state = rng.choice(fixture.jobs[user])
        headers = {"Authorization": f"Bearer {fixture.tokens[user]}"}
        try:
            # wait for a free connection here, cheaply: httpcore's pool costs CPU per
            # request waiting in it, which starves the server once a backlog builds up
            async with gate:
                sent = loop.time()
                if path is not None:
                    response = await client.get(path)
                else:
                    response = await client.get(f"/api/v1/jobs/{job_id}", headers=headers)
            done = loop.time()
            ok = response.status_code == 200 and (
                path is not None or response.json()["id"] == job_id
            )
            error = None if ok else f"HTTP {response.status_code}"
        except httpx.HTTPError as exc:
            done = sent = loop.time()
            error = type(exc).__name__
        if not record:
            return
        result.sent += 1
        if error is None:
            result.ok += 1
            result.latency.append(done - at)
            result.service.append(done - sent)
            result.kinds.append("queued" if state is JobStatus.QUEUED else "finished")
        else:
            result.errors[error] = result.errors.get(error, 0) + 1

    async with httpx.AsyncClient(base_url=base_url, limits=limits, timeout=30) as client:
        for phase, duration in (("warmup", warmup_s), ("measure", seconds)):
            record = phase == "measure"
            n = int(rate * duration)
            tasks = []
            t0 = loop.time() + 0.01
            if record:
                cpu0, server0 = _cpu_self(), _common.process_cpu_s(server_pid)
            for i in range(n):
                at = t0 + i / rate
                delay = at - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                tasks.append(asyncio.create_task(one(client, at, record)))
            await asyncio.gather(*tasks)
            if record:
                result.wall_s = loop.time() - t0
                result.client_cpu_s = _cpu_self() - cpu0
                result.server_cpu_s = _common.process_cpu_s(server_pid) - server0
    return result


async def _post_closed_loop(
    base_url: str, fixture: Fixture, clients: int, per_client: int, server_pid: int
) -> LoadResult:
    users = sorted(fixture.tokens)[:clients]
    result = LoadResult(0, 0, {}, [], [])
    loop = asyncio.get_running_loop()
    body = {"repository": "https://github.com/bench/policy.git", "ref": "main", "task": "push"}

    async def client_loop(user: int) -> None:
        headers = {"Authorization": f"Bearer {fixture.tokens[user]}"}
        async with httpx.AsyncClient(base_url=base_url, timeout=30) as client:
            for _ in range(per_client):
                t = loop.time()
                try:
                    response = await client.post("/api/v1/jobs", json=body, headers=headers)
                    error = None if response.status_code == 202 else f"HTTP {response.status_code}"
                except httpx.HTTPError as exc:
                    error = type(exc).__name__
                result.sent += 1
                if error is None:
                    result.ok += 1
                    result.latency.append(loop.time() - t)
                else:
                    result.errors[error] = result.errors.get(error, 0) + 1

    cpu0, server0 = _cpu_self(), _common.process_cpu_s(server_pid)
    t0 = loop.time()
    await asyncio.gather(*(client_loop(u) for u in users))
    result.wall_s = loop.time() - t0
    result.client_cpu_s = _cpu_self() - cpu0
    result.server_cpu_s = _common.process_cpu_s(server_pid) - server0
    return result


# -- query plans ----------------------------------------------------------------------------


class SqlCapture:
    def __init__(self, db: Database) -> None:
        self.db = db
        self.statements: list[tuple[str, Any]] = []

    def _before(self, _conn, _cursor, statement, parameters, _context, executemany):  # type: ignore[no-untyped-def]
        if not executemany:
            self.statements.append((statement, parameters))

    def __enter__(self) -> SqlCapture:
        event.listen(self.db.engine, "before_cursor_execute", self._before)
        return self

    def __exit__(self, *exc: object) -> None:
        event.remove(self.db.engine, "before_cursor_execute", self._before)


def explain(session: Any, statement: str, parameters: Any) -> list[str]:
    connection = session.connection()
    if connection.dialect.name == "sqlite":
        rows = connection.exec_driver_sql("EXPLAIN QUERY PLAN " + statement, parameters).all()
        # (id, parent, notused, detail): indent by depth
        depth: dict[int, int] = {0: -1}
        lines = []
        for node_id, parent, _unused, detail in rows:
            depth[node_id] = depth.get(parent, -1) + 1
            lines.append("  " * depth[node_id] + detail)
        return lines
    rows = connection.exec_driver_sql("EXPLAIN " + statement, parameters).all()
    return [r[0] for r in rows]


def plan_verdict(lines: list[str]) -> str:
    text_ = "\n".join(lines)
    scans = []
    for table in BIG_TABLES:
        if re.search(rf"\bSCAN {table}\b", text_) or re.search(rf"Seq Scan on {table}\b", text_):
            scans.append(table)
    if scans:
        return "FULL SCAN of " + ", ".join(scans)
    return "indexed (no full scan of jobs/job_events/artifacts)"


def _short_sql(statement: str) -> str:
    one_line = " ".join(statement.split())
    one_line = re.sub(r"SELECT .*? FROM", "SELECT ... FROM", one_line, count=1)
    return one_line if len(one_line) < 400 else one_line[:400] + " ..."


def print_plans(title: str, session: Any, statements: list[tuple[str, Any]]) -> list[str]:
    print(f"\n  -- {title}")
    seen = set()
    verdicts = []
    for statement, parameters in statements:
        verb = statement.lstrip().split(None, 1)[0].upper()
        if verb not in ("SELECT", "UPDATE", "DELETE") or statement in seen:
            continue
        seen.add(statement)
        lines = explain(session, statement, parameters)
        verdict = plan_verdict(lines)
        verdicts.append(verdict)
        print(f"  * {_short_sql(statement)}")
        for line in lines:
            print(f"      {line}")
        print(f"      => {verdict}")
    return verdicts


def show_query_plans(url: str, fixture: Fixture) -> list[str]:
    """The SQL the real code runs (captured from the engine) for GET /jobs/{id} on a queued
    job and on a finished one, and for one dispatcher round (reap, assign, unclaimed) plus
    a claim and a report; each EXPLAINed on the same database. Rolled back after."""
    db = Database(url)
    settings = ServerSettings(database_url=url, token_pepper=PEPPER)
    verdicts = []
    user = min(fixture.jobs)
    queued = next(j for j, s in fixture.jobs[user] if s is JobStatus.QUEUED)
    finished = next((j for j, s in fixture.jobs[user] if s is not JobStatus.QUEUED), queued)
    print(
        f"\nquery plans ({db.engine.dialect.name}, {fixture.n_jobs} jobs; captured from the "
        "engine while the real service functions ran):"
    )
    with db.read() as session:
        for label, job_id in (("queued", queued), ("finished", finished)):
            with SqlCapture(db) as capture:
                token = auth.lookup_token(session, fixture.tokens[user], PEPPER)
                assert token is not None and token.user is not None
                job = job_service.get_job(session, token.user, job_id)
                job_service.job_public(job, job_service.QueueSnapshot(session))
                session.expire_all()
            verdicts += print_plans(
                f"GET /api/v1/jobs/{{id}} of a {label} job (token lookup, user, job by id, "
                "QueueSnapshot, position count, robot)",
                session,
                capture.statements,
            )
    session = db.writer()
    try:
        session.execute(
            Robot.__table__.update().values(
                last_heartbeat_at=utcnow(), state=RobotState.IDLE, current_job_id=None
            )
        )
        with SqlCapture(db) as capture:
            robot_service.reap(session, settings)
            assignments = assign(session, settings)
            unclaimed(session)
            session.flush()
        verdicts += print_plans(
            f"dispatcher round: reap + assign + unclaimed ({len(assignments)} assignments)",
            session,
            capture.statements,
        )
        if assignments:
            a = assignments[0]
            robot = session.scalar(select(Robot).where(Robot.name == a.robot_name))
            with SqlCapture(db) as capture:
                robot_service.claim(session, robot, a.job_id)
                robot_service.report_state(
                    session, robot, a.job_id, JobStatus.RUNNING, None, None, None, settings
                )
                robot_service.heartbeat(session, robot)
                session.flush()
            verdicts += print_plans(
                "worker calls: claim + report_state + heartbeat", session, capture.statements
            )
    finally:
        session.rollback()
        session.close()
        db.dispose()
    return verdicts


# -- one size -------------------------------------------------------------------------------


@dataclass
class SizeResult:
    n_jobs: int
    n_queued: int
    fill_s: float
    get: LoadResult
    post: LoadResult
    server_rss_mib: float
    server_cpu_s: float


def run_size(backend: Backend, n_jobs: int, args: argparse.Namespace, plans: bool) -> SizeResult:
    url = backend.new_url(f"api_{n_jobs}")
    fixture = fill_api_db(url, n_jobs, args.queued_per_user, args.seed)
    print(
        f"\n== {n_jobs:,} jobs ({fixture.n_queued} queued, {n_jobs - fixture.n_queued:,} finished, "
        f"{N_USERS} users): filled in {fixture.fill_s:.1f} s (tables: {fixture.schema}; bulk "
        "INSERT ... VALUES, no job_events rows)"
    )

    def open_loop(api: ApiServer, path: str | None = None) -> LoadResult:
        return asyncio.run(
            _get_open_loop(
                api.base_url,
                fixture,
                args.rate,
                args.seconds,
                args.seed,
                api.pid,
                args.warmup,
                args.connections,
                path=path,
            )
        )

    baseline = None
    if args.baseline_commit != "none":
        # the same GET load on the same database, served by the older code first
        old = ApiServer(
            url,
            backend.tmp / f"server_old_{n_jobs}",
            _sse_old_code.pythonpath(args.baseline_commit),
        )
        try:
            baseline = open_loop(old)
        finally:
            old.stop()
    server = ApiServer(url, backend.tmp / f"server_{n_jobs}")
    try:
        get = open_loop(server)
        floor = open_loop(server, path="/healthz")
        post = asyncio.run(
            _post_closed_loop(
                server.base_url, fixture, args.post_clients, args.post_per_client, server.pid
            )
        )
    finally:
        rss, server_cpu = server.stop()
    report_size(n_jobs, get, post, args, rss)
    report_floor(get, floor, args)
    if baseline is not None:
        report_baseline(get, baseline, args)
    if plans:
        show_query_plans(url, fixture)
    return SizeResult(n_jobs, fixture.n_queued, fixture.fill_s, get, post, rss, server_cpu)


def report_size(
    n_jobs: int, get: LoadResult, post: LoadResult, args: argparse.Namespace, rss: float
) -> None:
    lat, svc = _ms(get.latency), _ms(get.service)
    kinds = np.asarray(get.kinds)
    lat_a = np.asarray(get.latency) * 1000
    print(
        f"GET /api/v1/jobs/{{id}} open loop, target {args.rate:.0f} req/s for {args.seconds:.0f} s "
        f"(after {args.warmup:.0f} s warm-up; {args.connections} keep-alive connections): "
        f"sent {get.sent}, ok {get.ok}, achieved "
        f"{get.rate:.1f} req/s, errors {sum(get.errors.values())} {get.errors or ''}"
    )
    print(
        f"  latency from scheduled send: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, "
        f"max {lat['max']:.2f} ms; from actual send (a connection free): p50 "
        f"{svc['p50']:.2f} ms, p99 "
        f"{svc['p99']:.2f} ms"
    )
    for kind in ("queued", "finished"):
        sel = lat_a[kinds == kind] if kinds.size else lat_a
        if sel.size:
            print(
                f"  {kind} jobs ({sel.size} requests): p50 {np.percentile(sel, 50):.2f} ms, "
                f"p99 {np.percentile(sel, 99):.2f} ms"
            )
    print(
        f"  server CPU {get.server_cpu_s:.2f} s = {1000 * get.server_cpu_s / max(1, get.sent):.2f} "
        f"ms per request; load generator CPU {get.client_cpu_s:.2f} s"
    )
    target_ok = get.rate >= 0.98 * args.rate and lat["p99"] <= 50 and not get.errors
    if n_jobs == 10_000 and args.rate == 200:
        print(
            "  target GET p99 <= 50 ms at 200 req/s with 10,000 jobs: "
            + ("MET" if target_ok else "NOT MET")
        )
    p = _ms(post.latency)
    print(
        f"POST /api/v1/jobs closed loop, {args.post_clients} clients (one user each) x "
        f"{args.post_per_client}: {post.ok} ok, {post.rate:.1f} req/s, p50 {p['p50']:.2f} ms, "
        f"p99 {p['p99']:.2f} ms, max {p['max']:.2f} ms, errors {sum(post.errors.values())} "
        f"{post.errors or ''}; server CPU "
        f"{1000 * post.server_cpu_s / max(1, post.sent):.2f} ms per request"
    )
    print(f"  server peak RSS (VmHWM of the uvicorn process): {rss:.1f} MiB")


def report_floor(get: LoadResult, floor: LoadResult, args: argparse.Namespace) -> None:
    bare = _ms(floor.latency)
    get_cpu_ms = get.server_cpu_s / max(get.ok, 1) * 1000
    floor_cpu_ms = floor.server_cpu_s / max(floor.ok, 1) * 1000
    print(
        f"framework floor, GET /healthz at {args.rate:.0f} req/s on the same server (no token, "
        f"no database): p50 {bare['p50']:.2f} ms, p99 {bare['p99']:.2f} ms, server CPU "
        f"{floor_cpu_ms:.2f} ms per request; GET /jobs/{{id}} costs "
        f"{get_cpu_ms - floor_cpu_ms:.2f} ms CPU above it"
    )


def report_baseline(get: LoadResult, baseline: LoadResult, args: argparse.Namespace) -> None:
    now, before = _ms(get.latency), _ms(baseline.latency)

    def cpu(result: LoadResult) -> float:
        return 1000 * result.server_cpu_s / max(1, result.sent)

    print(
        f"GET /api/v1/jobs/{{id}} at {args.rate:.0f} req/s, this code vs baseline (commit "
        f"{args.baseline_commit}, same database, same load, run just before): p50 "
        f"{now['p50']:.2f} vs {before['p50']:.2f} ms, p99 {now['p99']:.2f} vs "
        f"{before['p99']:.2f} ms, server CPU {cpu(get):.2f} vs {cpu(baseline):.2f} ms per "
        f"request, errors {sum(get.errors.values())} vs {sum(baseline.errors.values())}; goal "
        f"p99 <= 20 ms, <= 1 ms CPU: {'MET' if now['p99'] <= 20 and cpu(get) <= 1 else 'NOT MET'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--database", choices=("sqlite", "postgresql"), default="sqlite")
    parser.add_argument("--jobs", type=int, default=10_000)
    parser.add_argument("--sweep", action="store_true", help="1,000 / 10,000 / 100,000 jobs")
    parser.add_argument("--rate", type=float, default=200.0, help="GET requests per second")
    parser.add_argument("--seconds", type=float, default=20.0, help="GET measurement length")
    parser.add_argument("--warmup", type=float, default=3.0, help="GET warm-up at the same rate")
    parser.add_argument("--connections", type=int, default=8, help="GET client pool size")
    parser.add_argument("--queued-per-user", type=int, default=5)
    parser.add_argument("--post-clients", type=int, default=4)
    parser.add_argument("--post-per-client", type=int, default=250)
    parser.add_argument("--no-plans", action="store_true")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--baseline-commit",
        default=_sse_old_code.BEFORE_WAKEUPS,
        help="also serve the GET load with this commit's server first (a git worktree under "
        "/tmp), printed beside; 'none' skips it",
    )
    args = parser.parse_args()

    load = _common.MachineLoad()
    print(
        f"api_throughput: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, "
        f"{os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    try:
        backend = Backend(args.database)
    except RuntimeError as error:
        print(f"SKIPPED: {error}")
        _common.print_footer()
        return
    try:
        import uvicorn

        loops = [m for m in ("uvloop", "httptools") if importlib.util.find_spec(m)]
        print(f"database: {backend.describe()}")
        print(
            f"server: uvicorn {uvicorn.__version__} (1 worker process, 127.0.0.1, loop/http: "
            f"{', '.join(loops) or 'asyncio + h11 (no uvloop/httptools installed)'}), "
            f"create_app(ServerSettings()) from TRIFINGER_* env; client: httpx {httpx.__version__} "
            "AsyncClient, keep-alive, in this process"
        )
        sizes = [1_000, 10_000, 100_000] if args.sweep else [args.jobs]
        results = []
        for n in sizes:
            tracker = _common.MachineLoad()
            results.append(
                run_size(backend, n, args, plans=not args.no_plans and (n == max(sizes)))
            )
            print(
                f"  {tracker.report(tracked_s=results[-1].server_cpu_s)} (server counted as ours)"
            )
        if len(results) > 1:
            print(
                f"\nsweep ({backend.kind}; GET open loop at {args.rate:.0f} req/s, "
                f"{args.queued_per_user * N_USERS} queued jobs at every size):"
            )
            print(
                "| jobs | fill s | GET req/s | GET p50 ms | GET p99 ms | GET max ms | errors | "
                "server CPU ms/GET | POST req/s | POST p50 ms | POST p99 ms | server CPU ms/POST |"
            )
            print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            for r in results:
                g, p = _ms(r.get.latency), _ms(r.post.latency)
                print(
                    f"| {r.n_jobs:,} | {r.fill_s:.1f} | {r.get.rate:.1f} | {g['p50']:.2f} | "
                    f"{g['p99']:.2f} | {g['max']:.1f} | {sum(r.get.errors.values())} | "
                    f"{1000 * r.get.server_cpu_s / max(1, r.get.sent):.2f} | {r.post.rate:.1f} | "
                    f"{p['p50']:.2f} | {p['p99']:.2f} | "
                    f"{1000 * r.post.server_cpu_s / max(1, r.post.sent):.2f} |"
                )
    finally:
        backend.close()
    print(load.report())
    _common.print_footer()


if __name__ == "__main__":
    main()
