"""The dashboard: its pages and static files, and one live stream of fleet snapshots.

Pages (plain HTML and one ES module each, no build step; see ``server/dashboard/``),
served by ``pages``:

- ``GET /dashboard``: the fleet view (robots, queue per user, running jobs, recent
  failures, open alerts, operator actions);
- ``GET /dashboard/jobs/{id}``: a researcher's job page;
- ``GET /dashboard/leaderboard``: the benchmark's leaderboards (anyone signed in);
- ``GET /dashboard/static/{file}``: their scripts and style sheet.

The pages themselves carry no data and need no login; every datum comes from the API
(``router``, under the API prefix) with the token the user typed in (kept in the tab's
``sessionStorage``).

The live stream, ``GET /dashboard/events``, pushes a snapshot about every second. It
takes a bearer token or a short-lived *ticket* from ``POST /dashboard/ticket`` (a
browser's ``EventSource`` cannot send headers; why a ticket and not the token is told in
``deps``). A revoked token ends its streams: the stream re-checks its token every
``RECHECK_S`` seconds and every stream closes after ``STREAM_MAX_S`` (the page then asks
for a new ticket).

Scopes: ``fleet`` (operators and admins) is everything: robots with self-test history,
every user's queue, running jobs, recent failures and open alerts. ``own`` (anyone) is
what ``GET /robots`` shows plus the caller's own jobs; a researcher asking for
``fleet`` gets 403.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Callable
from datetime import datetime
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from trifinger_cluster.policy_interface.protocol.names import (
    ACTIVE_STATES,
    JOB_PAGE_PATH,
    JobStatus,
)

from .. import fleet, models
from ..errors import refusals
from ..jobs import QueueSnapshot, current_error
from ..models import Job, SelfTestRecord
from ..schemas import DashboardCaller, DashboardScope, StreamTicket
from .deps import (
    TICKET_TTL_S,
    Caller,
    CurrentCaller,
    DatabaseDep,
    SettingsDep,
    StreamCallerDep,
    issue_ticket,
    reload_caller,
)
from .inputs import MAX_ID, StrictJSONRoute

#: The pages, outside the API prefix.
pages = APIRouter(tags=["dashboard"], route_class=StrictJSONRoute)
#: What the pages read, under the API prefix.
router = APIRouter(prefix="/dashboard", tags=["dashboard"], route_class=StrictJSONRoute)

STATIC_DIR = Path(__file__).resolve().parent.parent / "dashboard"
#: Seconds between snapshots.
SNAPSHOT_INTERVAL_S = 1.0
#: Seconds between checks that the stream's token is still valid.
RECHECK_S = 15.0
#: A stream ends after this many seconds; the page reconnects with a new ticket.
STREAM_MAX_S = 15 * 60.0
#: Self-tests per robot in a snapshot's history (the sparkline).
HISTORY_LENGTH = 40
#: Rows of the recent-failures and running-jobs lists.
LIST_LIMIT = 25
#: Open alerts in a snapshot, newest first.
ALERT_LIMIT = 100
#: Characters of an error message kept in a snapshot.
ERROR_CHARS = 400
#: The self-test checks whose largest value the sparkline draws (joint position error).
SPARKLINE_CHECK_PREFIX = "reach_pose_"

#: "Recent failures" are jobs that ended so: a host error is retried (the job is queued
#: again and may still succeed), and a cancel is no failure.
_FAILURE_STATES = (JobStatus.FAILED, JobStatus.TIMED_OUT)
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}
#: No inline script or style attribute is needed: the pages build their DOM with
#: ``textContent`` and CSSOM only, so the policy can be strict.
_PAGE_HEADERS = {
    "Cache-Control": "no-cache",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": (
        "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
        "media-src 'self' blob:; "
        "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; "
        "form-action 'self'"
    ),
}


# -- pages ------------------------------------------------------------------------------


def _missing() -> HTTPException:
    # A wheel built without the dashboard's package data (pyproject's package-data).
    return HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        detail=f"the dashboard's files are not installed ({STATIC_DIR} is missing)",
    )


def _page(name: str) -> FileResponse:
    path = STATIC_DIR / name
    if not path.is_file():
        raise _missing()
    return FileResponse(path, media_type=_CONTENT_TYPES[".html"], headers=_PAGE_HEADERS)


@pages.get("/dashboard", include_in_schema=False)
@pages.get("/dashboard/", include_in_schema=False)
def fleet_page() -> FileResponse:
    return _page("index.html")


@pages.get(JOB_PAGE_PATH, include_in_schema=False)
def job_page(job_id: int) -> FileResponse:
    # The page reads the id from its own URL; an int here refuses nonsense paths early.
    del job_id
    return _page("job.html")


@pages.get("/dashboard/leaderboard", include_in_schema=False)
def leaderboard_page() -> FileResponse:
    # the board, its options and its robot set are the page's own query string
    return _page("leaderboard.html")


@pages.get("/dashboard/collections", include_in_schema=False)
def collections_page() -> FileResponse:
    # the chosen collection is the page's own query string (?name=)
    return _page("collections.html")


def _static_files() -> dict[str, Path]:
    """The files the static route may serve: exactly those in the folder, by name."""
    if not STATIC_DIR.is_dir():
        raise _missing()
    return {
        p.name: p
        for p in STATIC_DIR.iterdir()
        if p.is_file() and p.suffix in _CONTENT_TYPES and not p.name.startswith(".")
    }


@pages.get("/dashboard/static/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    path = _static_files().get(name)  # a lookup by name: no path ever reaches the disk
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no dashboard file {name!r}")
    return FileResponse(path, media_type=_CONTENT_TYPES[path.suffix], headers=_PAGE_HEADERS)


# -- who is calling, and what they may see ------------------------------------------------


def _resolve_scope(caller: Caller, requested: str | None) -> DashboardScope:
    if requested in (None, "", "auto"):
        return "fleet" if caller.is_operator else "own"
    if requested == "own":
        return "own"
    if requested == "fleet":
        if not caller.is_operator:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail="fleet-wide data is for operators; researchers see their own jobs "
                "(scope=own)",
            )
        return "fleet"
    raise HTTPException(422, detail="scope: fleet, own or auto")


@router.get(
    "/me", response_model=DashboardCaller, operation_id="dashboard_me", responses=refusals(401)
)
def me(caller: CurrentCaller) -> DashboardCaller:
    """Who the token belongs to: the page checks a typed-in token with this."""
    return DashboardCaller(name=caller.name, role=caller.role, operator=caller.is_operator)


@router.post(
    "/ticket",
    name="dashboard_ticket",
    response_model=StreamTicket,
    operation_id="dashboard_ticket",
    responses=refusals(401, 403, 422),
)
def ticket(
    request: Request,
    caller: CurrentCaller,
    settings: SettingsDep,
    scope: str | None = Query(default=None, description="fleet, own or auto (by role)"),
) -> StreamTicket:
    """A short-lived ticket for the event stream (EventSource cannot send headers)."""
    resolved = _resolve_scope(caller, scope)
    value = issue_ticket(settings, caller, resolved)
    events_path = request.app.url_path_for("dashboard_events")
    return StreamTicket(
        ticket=value, scope=resolved, expires_in=TICKET_TTL_S, url=f"{events_path}?ticket={value}"
    )


# -- snapshots --------------------------------------------------------------------------


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def _fraction(job: Job) -> float:
    """How much of the job has run, 0..1 (``progress_episode`` counts from 1 once running)."""
    if job.state is JobStatus.SUCCEEDED:
        return 1.0
    if job.progress_episode < 1 or job.n_episodes < 1:
        return 0.0
    within = job.progress_step / job.progress_episode_length if job.progress_episode_length else 0
    done = (job.progress_episode - 1 + min(1.0, within)) / job.n_episodes
    return round(max(0.0, min(1.0, done)), 4)


def _job(job: Job) -> dict[str, Any]:
    error = current_error(job)
    return {
        "id": job.id,
        "user": job.user.name,
        "state": job.state.value,
        "task": job.task,
        "robot": None if job.robot is None else job.robot.name,
        "attempt": job.attempt,
        "host_errors": job.host_errors,
        "progress": {
            "episode": job.progress_episode,
            "n_episodes": job.n_episodes,
            "step": job.progress_step,
            "episode_length": job.progress_episode_length,
            "fraction": _fraction(job),
        },
        "error": None if error is None else error[:ERROR_CHARS],
        "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at),
        "state_changed_at": _iso(job.state_changed_at),
    }


def _sparkline_point(record: SelfTestRecord) -> dict[str, Any]:
    values: list[float] = []
    thresholds: list[float] = []
    for check in record.checks or []:
        if not isinstance(check, dict):
            continue
        name = str(check.get("name", ""))
        value, threshold = check.get("value"), check.get("threshold")
        if name.startswith(SPARKLINE_CHECK_PREFIX) and isinstance(value, int | float):
            values.append(float(value))
            if isinstance(threshold, int | float):
                thresholds.append(float(threshold))
    return {
        "id": record.id,
        "at": _iso(record.created_at),
        "passed": record.passed,
        "value": max(values) if values else None,
        "threshold": min(thresholds) if thresholds else None,
    }


def _robot(row: fleet.FleetRow, caller: Caller, scope: DashboardScope) -> dict[str, Any]:
    robot, job, last = row.robot, row.current_job, row.last_self_test
    if job is not None and scope == "own" and job.user_id != caller.user_id:
        job = None  # someone else's: the id is public (GET /robots), the rest is not
    shown: dict[str, Any] = {
        "name": robot.name,
        "backend": robot.backend,
        "state": robot.state.value,
        "state_reason": robot.state_reason,
        "current_job_id": robot.current_job_id,
        "current_job": None if job is None else _job(job),
        "last_heartbeat_at": _iso(robot.last_heartbeat_at),
        "last_self_test": None if last is None else fleet.self_test_brief(last),
    }
    if scope == "fleet":
        shown["state_changed_at"] = _iso(robot.state_changed_at)
        shown["state_changed_by"] = robot.state_changed_by
        shown["self_tests"] = [_sparkline_point(r) for r in reversed(row.self_tests)]
    return shown


def _queue(session: Session, caller: Caller, scope: DashboardScope) -> list[dict[str, Any]]:
    """Per user: queued (waiting, and dispatched to a robot) and running jobs, and where
    the user's next job stands in the fair-share queue."""
    queues = fleet.queues_by_user(session, None if scope == "fleet" else caller.user_id)
    positions = QueueSnapshot(session)
    shown = []
    for queue in queues:
        entry: dict[str, Any] = {
            "user": queue.user,
            "queued": queue.queued,
            "dispatched": queue.dispatched,
            "running": queue.running,
            "next_job_id": None,
        }
        if queue.next_job is not None:
            entry["next_job_id"] = queue.next_job.id
            entry["next_position"] = positions.position(queue.next_job)
            entry["waiting_since"] = _iso(queue.next_job.queued_at)
        shown.append(entry)
    return shown


def build_snapshot(session: Session, caller: Caller, scope: DashboardScope) -> dict[str, Any]:
    """Everything the fleet view shows, as plain JSON-ready data."""
    own = None if scope == "fleet" else caller.user_id

    def latest(*states: JobStatus) -> list[dict[str, Any]]:
        return [_job(j) for j in fleet.latest_jobs(session, states, own, LIST_LIMIT)]

    rows = fleet.load_fleet(session, self_tests=HISTORY_LENGTH if scope == "fleet" else 1)
    snapshot: dict[str, Any] = {
        "scope": scope,
        "user": {"name": caller.name, "role": caller.role, "operator": caller.is_operator},
        "robots": [_robot(row, caller, scope) for row in rows],
        "queue": _queue(session, caller, scope),
        "running": latest(*ACTIVE_STATES),
        "failures": latest(*_FAILURE_STATES),
    }
    if scope == "fleet":
        # the open (unacknowledged) alerts, as GET /alerts?open=true has them
        alerts = fleet.alerts_public(session, True, ALERT_LIMIT)
        snapshot["alerts"] = [a.model_dump(mode="json") for a in alerts]
    if scope == "own":
        snapshot["queued"] = latest(JobStatus.QUEUED)
    return snapshot


def _timed_snapshot(session: Session, caller: Caller, scope: DashboardScope) -> dict[str, Any]:
    return {"at": _iso(models.utcnow()), **build_snapshot(session, caller, scope)}


class _SnapshotCache:
    """One snapshot per scope (and user, for ``own``) per interval, whatever the number
    of open dashboards: the database sees a few queries a second, not per viewer."""

    def __init__(self) -> None:
        self._entries: dict[tuple[str, int], tuple[float, dict[str, Any]]] = {}
        self._lock = asyncio.Lock()

    async def get(
        self, key: tuple[str, int], build: Callable[[], dict[str, Any]], max_age: float
    ) -> dict[str, Any]:
        async with self._lock:
            entry = self._entries.get(key)
            now = time.monotonic()
            if entry is not None and now - entry[0] < max_age:
                return entry[1]
            value = await run_in_threadpool(build)
            self._entries[key] = (time.monotonic(), value)
            return value


def _cache(request: Request) -> _SnapshotCache:
    cache = getattr(request.app.state, "dashboard_cache", None)
    if cache is None:
        cache = _SnapshotCache()
        request.app.state.dashboard_cache = cache
    return cache


@router.get("/snapshot", operation_id="dashboard_snapshot", responses=refusals(401, 403, 422))
def snapshot(
    caller: CurrentCaller, db: DatabaseDep, scope: str | None = Query(default=None)
) -> dict[str, Any]:
    """One snapshot, as the stream sends them (for scripts, and the page's first paint)."""
    resolved = _resolve_scope(caller, scope)
    with db.read() as session:
        return _timed_snapshot(session, caller, resolved)


# -- the stream ---------------------------------------------------------------------------


@router.get(
    "/events",
    name="dashboard_events",
    operation_id="dashboard_events",
    responses=refusals(401, 403, 422),
)
async def events(
    request: Request,
    auth: StreamCallerDep,
    db: DatabaseDep,
    scope: str | None = Query(default=None, description="with a bearer token: fleet or own"),
    limit: int | None = Query(default=None, ge=1, le=MAX_ID, description="close after this many"),
) -> StreamingResponse:
    """Server-sent events: a ``snapshot`` event about every second while connected.

    Authenticate with ``?ticket=`` (browsers) or ``Authorization: Bearer`` (scripts).
    An ``end`` event says why the stream closes (``reconnect`` after STREAM_MAX_S, or
    ``unauthorized`` when the token was revoked).
    """
    caller = auth.caller
    # a ticket's scope is checked again: the role may have changed since it was issued
    resolved = _resolve_scope(caller, scope if auth.ticket_scope is None else auth.ticket_scope)
    cache = _cache(request)
    key = (resolved, 0 if resolved == "fleet" else caller.user_id)

    def build() -> dict[str, Any]:
        with db.read() as session:
            return _timed_snapshot(session, caller, resolved)

    async def stream() -> AsyncIterator[str]:
        started = checked = time.monotonic()
        sent = 0
        yield f"retry: 2000\nevent: hello\ndata: {json.dumps({'scope': resolved})}\n\n"
        while True:
            now = time.monotonic()
            if now - checked >= RECHECK_S:
                checked = now
                if (
                    await run_in_threadpool(reload_caller, db, caller.token_id, caller.user_id)
                    is None
                ):
                    yield 'event: end\ndata: {"reason": "unauthorized"}\n\n'
                    return
            if now - started >= STREAM_MAX_S:
                yield 'event: end\ndata: {"reason": "reconnect"}\n\n'
                return
            data = await cache.get(key, build, SNAPSHOT_INTERVAL_S * 0.9)
            sent += 1
            yield f"id: {sent}\nevent: snapshot\ndata: {json.dumps(data)}\n\n"
            if limit is not None and sent >= limit:
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(SNAPSHOT_INTERVAL_S)

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


__all__ = ["STATIC_DIR", "build_snapshot", "pages", "router"]
