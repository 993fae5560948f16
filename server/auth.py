"""API tokens: random, shown once, stored as keyed hashes; roles."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import TypeVar

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session, joinedload

from .errors import NotFound
from .models import ApiToken, Campaign, Collection, Robot, Role, User

#: the rows a user owns by name
Owned = TypeVar("Owned", Campaign, Collection)

TOKEN_PREFIX_USER = "tfc_"
TOKEN_PREFIX_ROBOT = "tfr_"
_TOKEN_BYTES = 32


def hash_token(token: str, pepper: str) -> str:
    # Tokens carry 256 random bits, so a keyed fast hash is enough (no password stretching).
    return hmac.new(pepper.encode(), token.encode(), hashlib.sha256).hexdigest()


def _new_token(prefix: str) -> str:
    return prefix + secrets.token_urlsafe(_TOKEN_BYTES)


def issue_user_token(session: Session, user: User, pepper: str) -> str:
    """A new token for ``user``; the plain token is returned once and never stored."""
    token = _new_token(TOKEN_PREFIX_USER)
    session.add(ApiToken(token_hash=hash_token(token, pepper), prefix=token[:8], user_id=user.id))
    return token


def issue_robot_token(session: Session, robot: Robot, pepper: str) -> str:
    token = _new_token(TOKEN_PREFIX_ROBOT)
    session.add(ApiToken(token_hash=hash_token(token, pepper), prefix=token[:8], robot_id=robot.id))
    return token


#: the token's user or robot in the same query (every caller reads it); built once, as
#: building a select() costs more CPU than running it (every request runs this one)
_TOKEN_BY_HASH = (
    select(ApiToken)
    .options(joinedload(ApiToken.user), joinedload(ApiToken.robot))
    .where(ApiToken.token_hash == bindparam("token_hash"))
)


def lookup_token(session: Session, token: str, pepper: str) -> ApiToken | None:
    row = session.scalar(_TOKEN_BY_HASH, {"token_hash": hash_token(token, pepper)})
    if row is None or row.revoked_at is not None:
        return None
    return row


def create_user(session: Session, name: str, role: Role, email: str | None = None) -> User:
    user = User(name=name, role=role, email=email)
    session.add(user)
    session.flush()
    return user


def may_see_all_jobs(user: User) -> bool:
    return user.role in (Role.OPERATOR, Role.ADMIN)


def owned_by_name(session: Session, user: User, model: type[Owned], name: str, kind: str) -> Owned:
    """The ``model`` row (a campaign, a collection) called ``name``, if ``user`` owns it or
    may see every job; another researcher's is 404 as if it did not exist."""
    row = session.scalar(select(model).where(model.name == name).options(joinedload(model.user)))
    if row is None or (row.user_id != user.id and not may_see_all_jobs(user)):
        raise NotFound(f"{kind} {name!r} not found")
    return row


def owned_rows(session: Session, user: User, model: type[Owned]) -> list[Owned]:
    """The ``model`` rows ``user`` owns (every row for an operator), newest first."""
    query = select(model).options(joinedload(model.user)).order_by(model.id.desc())
    if not may_see_all_jobs(user):
        query = query.where(model.user_id == user.id)
    return list(session.scalars(query).all())
