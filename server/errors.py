"""Errors the services raise; the API turns each into an HTTP status with the message."""

from __future__ import annotations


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
