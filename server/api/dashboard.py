"""The dashboard: its pages and static files, and one live stream of fleet snapshots.

Pages (plain HTML and one ES module each, no build step; see ``server/dashboard/``):

- ``GET /dashboard``: the fleet view (robots, queue per user, running jobs, recent
  failures, open alerts, operator actions);
- ``GET /dashboard/jobs/{id}``: a researcher's job page;
- ``GET /dashboard/static/{file}``: their scripts and style sheet.

The pages themselves carry no data and need no login; every datum comes from the API
with the token the user typed in (kept in the tab's ``sessionStorage``).

The live stream, ``GET /api/v1/dashboard/events``, pushes a snapshot about every second.
A browser's ``EventSource`` cannot send an ``Authorization`` header, so the stream also
accepts a *ticket* in the query string: ``POST /api/v1/dashboard/ticket`` (with the
bearer token) returns one, signed with a key derived from the token pepper, valid for
``TICKET_TTL_S`` seconds, naming the token it was issued for and the snapshot scope.

Why a ticket and not ``?token=``: a query string lands in access logs, proxy logs and
browser history. An API token there would be a long-lived credential for the whole API
sitting in log files; a ticket in the same place only opens this one read-only stream,
and only for a minute. The cost: tickets are stateless, so one can be replayed within
its minute by whoever saw the URL (not single-use; that would need shared server state
across API processes), and a client needs one extra request per (re)connection. A
revoked token ends its streams: the stream re-checks its token every
``RECHECK_S`` seconds and every stream closes after ``STREAM_MAX_S`` (the page then asks
for a new ticket).

Scopes: ``fleet`` (operators and admins) is everything: robots with self-test history,
every user's queue, running jobs, recent failures and open alerts. ``own`` (anyone) is
what ``GET /api/v1/robots`` shows plus the caller's own jobs; a researcher asking for
``fleet`` gets 403.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import hmac
import json
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel
from sqlalchemy import func, select
from sqlalchemy.orm import Session, joinedload
from starlette.concurrency import run_in_threadpool

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .. import alerts as alert_service
from .. import models
from ..auth import lookup_token
from ..db import Database
from ..errors import refusals
from ..job_states import ACTIVE_STATES
from ..jobs import QueueSnapshot, current_error
from ..models import ApiToken, Job, Robot, SelfTestRecord, User
from ..settings import ServerSettings
from .deps import Credentials, DatabaseDep, SettingsDep
from .inputs import MAX_ID, StrictJSONRoute
from .operators import alert_public

router = APIRouter(tags=["dashboard"], route_class=StrictJSONRoute)

API = "/api/v1/dashboard"
STATIC_DIR = Path(__file__).resolve().parent.parent / "dashboard"
#: Seconds a stream ticket stays valid (to connect; a connected stream lives on).
TICKET_TTL_S = 60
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

Scope = Literal["fleet", "own"]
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


@router.get("/dashboard", include_in_schema=False)
@router.get("/dashboard/", include_in_schema=False)
def fleet_page() -> FileResponse:
    return _page("index.html")


@router.get("/dashboard/jobs/{job_id}", include_in_schema=False)
def job_page(job_id: int) -> FileResponse:
    # The page reads the id from its own URL; an int here refuses nonsense paths early.
    del job_id
    return _page("job.html")


def _static_files() -> dict[str, Path]:
    """The files the static route may serve: exactly those in the folder, by name."""
    if not STATIC_DIR.is_dir():
        raise _missing()
    return {
        p.name: p
        for p in STATIC_DIR.iterdir()
        if p.is_file() and p.suffix in _CONTENT_TYPES and not p.name.startswith(".")
    }


@router.get("/dashboard/static/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    path = _static_files().get(name)  # a lookup by name: no path ever reaches the disk
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no dashboard file {name!r}")
    return FileResponse(path, media_type=_CONTENT_TYPES[path.suffix], headers=_PAGE_HEADERS)


# -- who is calling ---------------------------------------------------------------------


@dataclass(frozen=True)
class Caller:
    user_id: int
    name: str
    role: str
    token_id: int

    @property
    def is_operator(self) -> bool:
        return self.role in (models.Role.OPERATOR.value, models.Role.ADMIN.value)


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=message, headers={"WWW-Authenticate": "Bearer"}
    )


def _caller_of(token: ApiToken | None) -> Caller | None:
    if token is None or token.user is None:
        return None
    return Caller(token.user.id, token.user.name, token.user.role.value, token.id)


def bearer_caller(credentials: Credentials, db: DatabaseDep, settings: SettingsDep) -> Caller:
    if credentials is None:
        raise _unauthorized("missing token: pass 'Authorization: Bearer <token>'")
    with db.read() as session:
        caller = _caller_of(lookup_token(session, credentials.credentials, settings.token_pepper))
    if caller is None:
        raise _unauthorized("token not valid (revoked, mistyped, or a robot's)")
    return caller


BearerCaller = Annotated[Caller, Depends(bearer_caller)]


def _reload_caller(db: Database, token_id: int, user_id: int) -> Caller | None:
    """The caller behind a token id, if the token is still valid and still that user's."""
    with db.read() as session:
        token = session.get(ApiToken, token_id, options=[joinedload(ApiToken.user)])
        if token is None or token.revoked_at is not None or token.user_id != user_id:
            return None
        return _caller_of(token)


def _resolve_scope(caller: Caller, requested: str | None) -> Scope:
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


class Me(BaseModel):
    name: str
    role: str
    operator: bool


@router.get(f"{API}/me", response_model=Me, operation_id="dashboard_me", responses=refusals(401))
def me(caller: BearerCaller) -> Me:
    """Who the token belongs to: the page checks a typed-in token with this."""
    return Me(name=caller.name, role=caller.role, operator=caller.is_operator)


# -- tickets ----------------------------------------------------------------------------


class Ticket(BaseModel):
    ticket: str
    scope: Scope
    expires_in: int
    #: the stream's URL with the ticket in it, ready for ``new EventSource(url)``
    url: str


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _ticket_key(pepper: str) -> bytes:
    # A key of its own, so that a ticket signature can never pass for a token hash.
    return hmac.new(pepper.encode(), b"trifinger-dashboard-ticket-v1", hashlib.sha256).digest()


def issue_ticket(settings: ServerSettings, caller: Caller, scope: Scope) -> str:
    claims = {
        "t": caller.token_id,
        "u": caller.user_id,
        "s": scope,
        "e": int(time.time()) + TICKET_TTL_S,
    }
    body = _b64(json.dumps(claims, separators=(",", ":")).encode())
    signature = _b64(hmac.new(_ticket_key(settings.token_pepper), body.encode(), "sha256").digest())
    return f"{body}.{signature}"


def read_ticket(settings: ServerSettings, ticket: str) -> dict[str, Any] | None:
    """The ticket's claims if its signature holds and it has not expired; else None."""
    body, _, signature = ticket.partition(".")
    expected = hmac.new(_ticket_key(settings.token_pepper), body.encode(), "sha256").digest()
    try:
        if not hmac.compare_digest(_unb64(signature), expected):
            return None
        claims = json.loads(_unb64(body))
    except (binascii.Error, ValueError):
        return None
    if not isinstance(claims, dict) or not isinstance(claims.get("e"), int):
        return None
    if claims["e"] < time.time() or claims.get("s") not in ("fleet", "own"):
        return None
    if not isinstance(claims.get("t"), int) or not isinstance(claims.get("u"), int):
        return None
    return claims


@router.post(
    f"{API}/ticket",
    response_model=Ticket,
    operation_id="dashboard_ticket",
    responses=refusals(401, 403, 422),
)
def ticket(
    caller: BearerCaller,
    settings: SettingsDep,
    scope: str | None = Query(default=None, description="fleet, own or auto (by role)"),
) -> Ticket:
    """A short-lived ticket for the event stream (EventSource cannot send headers)."""
    resolved = _resolve_scope(caller, scope)
    value = issue_ticket(settings, caller, resolved)
    return Ticket(
        ticket=value,
        scope=resolved,
        expires_in=TICKET_TTL_S,
        url=f"{API}/events?ticket={value}",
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


def _robots(session: Session, caller: Caller, scope: Scope) -> list[dict[str, Any]]:
    robots = session.scalars(select(Robot).order_by(Robot.name)).all()
    current_ids = [r.current_job_id for r in robots if r.current_job_id is not None]
    current = {
        j.id: j
        for j in session.scalars(
            select(Job)
            .options(joinedload(Job.user), joinedload(Job.robot))
            .where(Job.id.in_(current_ids))
        ).all()
    }
    rows = []
    for robot in robots:
        history = session.scalars(
            select(SelfTestRecord)
            .where(SelfTestRecord.robot_id == robot.id)
            .order_by(SelfTestRecord.id.desc())
            .limit(HISTORY_LENGTH if scope == "fleet" else 1)
        ).all()
        last = history[0] if history else None
        job = current.get(robot.current_job_id) if robot.current_job_id is not None else None
        if job is not None and scope == "own" and job.user_id != caller.user_id:
            job = None  # someone else's: the id is public (GET /robots), the rest is not
        row: dict[str, Any] = {
            "name": robot.name,
            "backend": robot.backend,
            "state": robot.state.value,
            "state_reason": robot.state_reason,
            "current_job_id": robot.current_job_id,
            "current_job": None if job is None else _job(job),
            "last_heartbeat_at": _iso(robot.last_heartbeat_at),
            "last_self_test": None
            if last is None
            else {
                "passed": last.passed,
                "summary": last.summary,
                "at": _iso(last.created_at),
                "job_id": last.job_id,
            },
        }
        if scope == "fleet":
            row["state_changed_at"] = _iso(robot.state_changed_at)
            row["state_changed_by"] = robot.state_changed_by
            row["self_tests"] = [_sparkline_point(r) for r in reversed(history)]
        rows.append(row)
    return rows


def _queue(session: Session, caller: Caller, scope: Scope) -> list[dict[str, Any]]:
    """Per user: queued (waiting, and dispatched to a robot) and running jobs, and where
    the user's next job stands in the fair-share queue."""
    open_states = [JobStatus.QUEUED, *ACTIVE_STATES]
    query = (
        select(User.id, User.name, Job.state, Job.robot_id.is_not(None), func.count())
        .join(User, Job.user_id == User.id)
        .where(Job.state.in_(open_states))
        .group_by(User.id, User.name, Job.state, Job.robot_id.is_not(None))
    )
    if scope == "own":
        query = query.where(Job.user_id == caller.user_id)
    per_user: dict[int, dict[str, Any]] = {}
    for user_id, name, state, dispatched, count in session.execute(query).all():
        entry = per_user.setdefault(
            user_id,
            {"user": name, "queued": 0, "dispatched": 0, "running": 0, "next_job_id": None},
        )
        if state is JobStatus.QUEUED:
            entry["dispatched" if dispatched else "queued"] += int(count)
        else:
            entry["running"] += int(count)
    snapshot = QueueSnapshot(session)
    for user_id, entry in per_user.items():
        first = session.scalar(
            select(Job)
            .where(Job.user_id == user_id, Job.state == JobStatus.QUEUED, Job.robot_id.is_(None))
            .order_by(Job.id)
            .limit(1)
        )
        if first is not None:
            entry["next_job_id"] = first.id
            entry["next_position"] = snapshot.position(first)
            entry["waiting_since"] = _iso(first.queued_at)
    return sorted(per_user.values(), key=lambda e: (-e["queued"] - e["dispatched"], e["user"]))


def _jobs(session: Session, caller: Caller, scope: Scope, *conditions: Any) -> list[Any]:
    query = select(Job).options(joinedload(Job.user), joinedload(Job.robot)).where(*conditions)
    if scope == "own":
        query = query.where(Job.user_id == caller.user_id)
    return list(session.scalars(query.order_by(Job.state_changed_at.desc()).limit(LIST_LIMIT)))


def _alerts(session: Session) -> list[dict[str, Any]]:
    """Open (unacknowledged) alerts, as ``GET /api/v1/alerts?open=true`` has them."""
    found = alert_service.list_alerts(session, True, ALERT_LIMIT)
    return [alert_public(a).model_dump(mode="json") for a in found]


def build_snapshot(session: Session, caller: Caller, scope: Scope) -> dict[str, Any]:
    """Everything the fleet view shows, as plain JSON-ready data."""
    failures = _jobs(session, caller, scope, Job.state.in_(_FAILURE_STATES))
    snapshot: dict[str, Any] = {
        "scope": scope,
        "user": {"name": caller.name, "role": caller.role, "operator": caller.is_operator},
        "robots": _robots(session, caller, scope),
        "queue": _queue(session, caller, scope),
        "running": [_job(j) for j in _jobs(session, caller, scope, Job.state.in_(ACTIVE_STATES))],
        "failures": [_job(j) for j in failures],
    }
    if scope == "fleet":
        snapshot["alerts"] = _alerts(session)
    if scope == "own":
        snapshot["queued"] = [
            _job(j) for j in _jobs(session, caller, scope, Job.state == JobStatus.QUEUED)
        ]
    return snapshot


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


@router.get(f"{API}/snapshot", operation_id="dashboard_snapshot", responses=refusals(401, 403, 422))
def snapshot(
    caller: BearerCaller, db: DatabaseDep, scope: str | None = Query(default=None)
) -> dict[str, Any]:
    """One snapshot, as the stream sends them (for scripts, and the page's first paint)."""
    resolved = _resolve_scope(caller, scope)
    with db.read() as session:
        return {"at": _iso(models.utcnow()), **build_snapshot(session, caller, resolved)}


@router.get(f"{API}/events", operation_id="dashboard_events", responses=refusals(401, 403, 422))
async def events(
    request: Request,
    credentials: Credentials,
    db: DatabaseDep,
    settings: SettingsDep,
    ticket: str | None = Query(default=None, description="from POST /dashboard/ticket"),
    scope: str | None = Query(default=None, description="with a bearer token: fleet or own"),
    limit: int | None = Query(default=None, ge=1, le=MAX_ID, description="close after this many"),
) -> StreamingResponse:
    """Server-sent events: a ``snapshot`` event about every second while connected.

    Authenticate with ``?ticket=`` (browsers) or ``Authorization: Bearer`` (scripts).
    An ``end`` event says why the stream closes (``reconnect`` after STREAM_MAX_S, or
    ``unauthorized`` when the token was revoked).
    """
    caller: Caller | None
    resolved: Scope
    if ticket is not None:
        claims = read_ticket(settings, ticket)
        if claims is None:
            raise _unauthorized("ticket not valid or expired: POST /api/v1/dashboard/ticket")
        caller = await run_in_threadpool(_reload_caller, db, claims["t"], claims["u"])
        if caller is None:
            raise _unauthorized("the ticket's token was revoked")
        resolved = _resolve_scope(caller, claims["s"])  # the role may have changed since
    else:
        caller = await run_in_threadpool(bearer_caller, credentials, db, settings)
        resolved = _resolve_scope(caller, scope)
    cache = _cache(request)
    key = (resolved, 0 if resolved == "fleet" else caller.user_id)
    token_id, user_id = caller.token_id, caller.user_id

    def build() -> dict[str, Any]:
        assert caller is not None
        with db.read() as session:
            return {"at": _iso(models.utcnow()), **build_snapshot(session, caller, resolved)}

    async def stream() -> AsyncIterator[str]:
        started = checked = time.monotonic()
        sent = 0
        yield f"retry: 2000\nevent: hello\ndata: {json.dumps({'scope': resolved})}\n\n"
        while True:
            now = time.monotonic()
            if now - checked >= RECHECK_S:
                checked = now
                if await run_in_threadpool(_reload_caller, db, token_id, user_id) is None:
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


__all__ = ["API", "STATIC_DIR", "build_snapshot", "issue_ticket", "read_ticket", "router"]
