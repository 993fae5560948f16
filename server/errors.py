"""Errors the services raise; the API turns each into an HTTP status with the message."""

from __future__ import annotations

from typing import Any

from .schemas import ErrorMessage, InvalidRequest


class ServiceError(Exception):
    status_code = 400

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class QuotaExceeded(ServiceError):
    status_code = 429


class Invalid(ServiceError):
    status_code = 422


class Forbidden(ServiceError):
    status_code = 403


_WHY = {
    401: "No token, or one not valid here (mistyped, revoked, or a user's token on a robot's "
    "route or the other way round)",
    403: "The token's role may not do this (operators and admins only)",
    404: "No such resource, or not the caller's",
    409: "The resource's current state does not allow this",
    413: "The request body is over the server's limit",
    422: "The input is not valid: `detail` says what to fix (a list of field errors, or one "
    "message)",
    429: "A quota is reached: wait until one of your jobs ends (or its videos are done)",
    503: "Not ready: the reason is in `detail`",
}


def refusals(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of a route's refusals, each with its schema:
    ``@router.get(..., responses=refusals(404, 422))``."""
    return {
        code: {"model": InvalidRequest if code == 422 else ErrorMessage, "description": _WHY[code]}
        for code in codes
    }
