"""Typed one-word dependencies of the routes."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from ..artifacts import ArtifactStore
from ..auth import lookup_token
from ..db import Database
from ..models import Robot, Role, User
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


def current_user(credentials: Credentials, db: DatabaseDep, settings: SettingsDep) -> User:
    if credentials is None:
        raise _unauthorized(f"missing token: {_LOGIN_HINT}")
    with db.read() as session:
        token = lookup_token(session, credentials.credentials, settings.token_pepper)
        if token is None or token.user is None:
            raise _unauthorized(f"token not valid: {_LOGIN_HINT}")
        user = token.user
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
