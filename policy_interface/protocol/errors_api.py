"""The bodies of refused requests (4xx), the same on every route of both APIs."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class ErrorMessage(BaseModel):
    """A refused request: ``detail`` says what was wrong and what to do."""

    detail: str


class FieldError(BaseModel):
    """One invalid input: where (``loc``), what to fix (``msg``), and the value sent."""

    type: str
    #: e.g. ``["body", "n_episodes"]``, ``["path", "job_id"]``, ``["header", "last-event-id"]``
    loc: list[str | int]
    msg: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class InvalidRequest(BaseModel):
    """422: the field errors of a request that does not match the schema, or one message
    from a check beyond it (an unknown robot, a disallowed host, a wrong attempt, ...)."""

    detail: str | list[FieldError]
