"""Typed one-word dependencies of the routes, and who is calling.

Who is calling: a user's token (``CurrentUser``, ``OperatorUser``, ``CurrentCaller``), a
robot's token (``CurrentRobot``), or, for the dashboard's event stream, a *ticket*
(``StreamCallerDep``).

A browser's ``EventSource`` cannot send an ``Authorization`` header, so the stream also
accepts a ticket in the query string: ``POST /dashboard/ticket`` (with the bearer token)
returns one, signed with a key derived from the token pepper, valid for
``TICKET_TTL_S`` seconds, naming the token it was issued for and the snapshot scope.

Why a ticket and not ``?token=``: a query string lands in access logs, proxy logs and
browser history. An API token there would be a long-lived credential for the whole API
sitting in log files; a ticket in the same place only opens this one read-only stream,
and only for a minute. The cost: tickets are stateless, so one can be replayed within
its minute by whoever saw the URL (not single-use; that would need shared server state
across API processes), and a client needs one extra request per (re)connection. A
stream outlives its ticket, so it rechecks its token (:func:`reload_caller`).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, joinedload

from ..artifacts import ArtifactStore
from ..auth import lookup_token
from ..db import Database
from ..models import ApiToken, Robot, Role, User
from ..schemas import DashboardScope as Scope
from ..settings import ServerSettings

_bearer = HTTPBearer(auto_error=False)
# The trivial dependencies are async on purpose: FastAPI runs sync ones in a thread pool,
# and each hand-off costs more than the work itself.
_LOGIN_HINT = "pass an API token as 'Authorization: Bearer <token>' (trifinger-submit login)"


async def get_settings(request: Request) -> ServerSettings:
    settings: ServerSettings = request.app.state.settings
    return settings


async def get_database(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


async def get_store(request: Request) -> ArtifactStore:
    store: ArtifactStore = request.app.state.store
    return store


SettingsDep = Annotated[ServerSettings, Depends(get_settings)]
DatabaseDep = Annotated[Database, Depends(get_database)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]


def read_session(db: DatabaseDep) -> Iterator[Session]:
    with db.read() as session:
        yield session


def write_session(db: DatabaseDep) -> Iterator[Session]:
    with db.write() as session:
        yield session


SessionDep = Annotated[Session, Depends(read_session)]
#: Commits when the route returns, before the response is sent (``scope="function"``): a
#: commit that fails is the request's error, never a 2xx for a write that was lost.
WriteSessionDep = Annotated[Session, Depends(write_session, scope="function")]
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=message, headers={"WWW-Authenticate": "Bearer"}
    )


def _user_token(
    session: Session, credentials: HTTPAuthorizationCredentials | None, settings: ServerSettings
) -> ApiToken:
    """The valid user token of the request, its user loaded; 401 otherwise."""
    if credentials is None:
        raise _unauthorized(f"missing token: {_LOGIN_HINT}")
    token = lookup_token(session, credentials.credentials, settings.token_pepper)
    if token is None or token.user is None:
        raise _unauthorized(f"token not valid: {_LOGIN_HINT}")
    return token


async def bearer(credentials: Credentials) -> HTTPAuthorizationCredentials:
    """The bearer token, not checked yet (401 if there is none): for a hot route that
    checks it in its own session (:func:`user_of`), one session and one thread hop per
    request instead of one each for the check and the route."""
    if credentials is None:
        raise _unauthorized(f"missing token: {_LOGIN_HINT}")
    return credentials


BearerDep = Annotated[HTTPAuthorizationCredentials, Depends(bearer)]


def user_of(session: Session, credentials: BearerDep, settings: ServerSettings) -> User:
    """The user of a valid token (401 otherwise), in the caller's session."""
    user = _user_token(session, credentials, settings).user
    assert user is not None
    return user


def current_user(credentials: Credentials, db: DatabaseDep, settings: SettingsDep) -> User:
    with db.read() as session:
        user = _user_token(session, credentials, settings).user
        assert user is not None
        session.expunge(user)
    return user


def current_robot(credentials: Credentials, db: DatabaseDep, settings: SettingsDep) -> Robot:
    if credentials is None:
        raise _unauthorized("missing robot token")
    with db.read() as session:
        token = lookup_token(session, credentials.credentials, settings.token_pepper)
        if token is None or token.robot is None:
            raise _unauthorized("not a robot token")
        robot = token.robot
        session.expunge(robot)
    return robot


CurrentUser = Annotated[User, Depends(current_user)]
CurrentRobot = Annotated[Robot, Depends(current_robot)]


def operator_user(user: CurrentUser) -> User:
    if user.role not in (Role.OPERATOR, Role.ADMIN):
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail="operators only")
    return user


OperatorUser = Annotated[User, Depends(operator_user)]


# -- the dashboard's callers: who, and by which token ---------------------------------


@dataclass(frozen=True)
class Caller:
    """A user and the token they call with (a stream rechecks that token)."""

    user_id: int
    name: str
    role: str
    token_id: int

    @property
    def is_operator(self) -> bool:
        return self.role in (Role.OPERATOR.value, Role.ADMIN.value)


def _caller_of(token: ApiToken) -> Caller:
    assert token.user is not None
    return Caller(token.user.id, token.user.name, token.user.role.value, token.id)


def current_caller(credentials: Credentials, db: DatabaseDep, settings: SettingsDep) -> Caller:
    with db.read() as session:
        return _caller_of(_user_token(session, credentials, settings))


CurrentCaller = Annotated[Caller, Depends(current_caller)]


def reload_caller(db: Database, token_id: int, user_id: int) -> Caller | None:
    """The caller behind a token id, if the token is still valid and still that user's."""
    with db.read() as session:
        token = session.get(ApiToken, token_id, options=[joinedload(ApiToken.user)])
        if token is None or token.revoked_at is not None or token.user_id != user_id:
            return None
        return _caller_of(token)


# -- stream tickets ---------------------------------------------------------------------

#: Seconds a stream ticket stays valid (to connect; a connected stream lives on).
TICKET_TTL_S = 60


@dataclass(frozen=True)
class TicketClaims:
    token_id: int
    user_id: int
    scope: Scope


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


def read_ticket(settings: ServerSettings, ticket: str) -> TicketClaims | None:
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
    scope = claims.get("s")
    if claims["e"] < time.time() or (scope != "fleet" and scope != "own"):
        return None
    token_id, user_id = claims.get("t"), claims.get("u")
    if not isinstance(token_id, int) or not isinstance(user_id, int):
        return None
    return TicketClaims(token_id, user_id, scope)


@dataclass(frozen=True)
class StreamCaller:
    caller: Caller
    #: the scope the ticket was issued for; None when the caller sent a bearer token
    ticket_scope: Scope | None


def stream_caller(
    request: Request,
    credentials: Credentials,
    db: DatabaseDep,
    settings: SettingsDep,
    ticket: str | None = Query(default=None, description="from POST /dashboard/ticket"),
) -> StreamCaller:
    """The caller of an event stream: by ``?ticket=`` (browsers) or a bearer token."""
    if ticket is None:
        return StreamCaller(current_caller(credentials, db, settings), None)
    claims = read_ticket(settings, ticket)
    if claims is None:
        where = request.app.url_path_for("dashboard_ticket")
        raise _unauthorized(f"ticket not valid or expired: POST {where} for a new one")
    caller = reload_caller(db, claims.token_id, claims.user_id)
    if caller is None:
        raise _unauthorized("the ticket's token was revoked")
    return StreamCaller(caller, claims.scope)


StreamCallerDep = Annotated[StreamCaller, Depends(stream_caller)]
