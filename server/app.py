"""The FastAPI application: ``create_app(settings)``; routes live in ``api/``."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from trifinger_cluster.policy_interface.protocol.names import API_PREFIX

from . import wakeup
from .api import router as routes
from .api.inputs import validation_error_response
from .api_liveness import ApiLiveness
from .artifacts import ArtifactStore
from .backup import check_on_start
from .db import Database
from .errors import ServiceError
from .event_hub import JobEventHub
from .favicon import favicon_ico
from .job_states import IllegalTransition
from .metrics import registry, scrape_refusal
from .notify import Notifier
from .robot_states import IllegalRobotTransition
from .settings import ServerSettings

#: Routes whose bodies may exceed the general limit (artifact uploads from workers).
_LARGE_BODY_PREFIX = f"{API_PREFIX}/internal/jobs/"


class BodySizeLimit:
    """Refuses request bodies over the limit, whether or not Content-Length is honest."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or (
            scope["path"].startswith(_LARGE_BODY_PREFIX) and "/artifacts/" in scope["path"]
        ):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await _too_large(send, self.max_bytes)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _BodyTooLarge(self.max_bytes)
            return message

        try:
            await self.app(scope, limited, send)
        except _BodyTooLarge:
            await _too_large(send, self.max_bytes)


class _BodyTooLarge(HTTPException):
    """An HTTPException, so that FastAPI's body parsing passes it on as it is (it turns any
    other exception raised while reading the body into a 400)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, _too_large_detail(limit))


def _too_large_detail(limit: int) -> str:
    return f"request body over the limit of {limit} bytes"


async def _too_large(send: Send, limit: int) -> None:
    body = json.dumps({"detail": _too_large_detail(limit)}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json")],
        }
    )
    await send({"type": "http.response.body", "body": body})


def create_app(settings: ServerSettings | None = None, db: Database | None = None) -> FastAPI:
    settings = settings or ServerSettings()
    database = db or Database(settings.database_url)
    # refuse to serve a corrupt SQLite file (quick_check), with what to do (backup.py)
    check_on_start(database.url)
    # this process's commits wake the dispatcher and the job event streams (wakeup.py)
    wakeups = wakeup.wakeups_for(settings) if settings.wakeups else None
    if wakeups is not None:
        wakeup.attach(database, wakeups)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # alert deliveries are sent from a thread, never inside a request
        notifier = None
        if settings.alert_delivery_interval_s > 0:
            notifier = Notifier(database, settings, settings.alert_delivery_interval_s)
            notifier.start()
        # tells the dispatcher's reaper that robots can be heard (api_liveness.py)
        liveness = ApiLiveness(database, settings)
        liveness.start()
        _app.state.api_liveness = liveness
        try:
            yield
        finally:
            liveness.stop()
            if notifier is not None:
                notifier.stop()
            if wakeups is not None:
                wakeups.close()

    app = FastAPI(
        title="trifinger-cluster",
        version="0.1.0",
        description="Job submission service of a TriFinger robot cluster.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = database
    app.state.store = ArtifactStore(settings.artifact_dir)
    app.state.event_hub = JobEventHub(database, wakeups)
    metrics_registry = registry(database, settings)

    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, error: ServiceError) -> JSONResponse:
        return JSONResponse(status_code=error.status_code, content={"detail": error.message})

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_request: Request, error: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler fails on the input it echoes when that is inf, NaN or a
        # lone surrogate (a 500); this one makes the echo JSON-safe.
        return validation_error_response(error)

    @app.exception_handler(IllegalTransition)
    async def _illegal_transition(_request: Request, error: IllegalTransition) -> JSONResponse:
        # A worker reporting a move the state machine refuses: a conflict, not a 500.
        return JSONResponse(status_code=409, content={"detail": str(error)})

    @app.exception_handler(IllegalRobotTransition)
    async def _illegal_robot_transition(
        _request: Request, error: IllegalRobotTransition
    ) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(error)})

    @app.get("/metrics", include_in_schema=False)
    def metrics(request: Request) -> Response:
        """Prometheus text format, read from the database now; for the scrape token only
        (the metrics name users and robots)."""
        refusal = scrape_refusal(settings.metrics_token, request.headers.get("authorization"))
        if refusal is not None:
            return refusal
        return Response(generate_latest(metrics_registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        """The icon every browser asks for unprompted (no 404 in the dashboard's console)."""
        return Response(
            favicon_ico(),
            media_type="image/x-icon",
            headers={"Cache-Control": "public, max-age=86400"},
        )

    app.include_router(routes)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_request_bytes)
    return app


def app_factory() -> Any:
    """For ``uvicorn --factory trifinger_cluster.server.app:app_factory``."""
    return create_app()
