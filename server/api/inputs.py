"""What every route accepts, checked before a route runs: no input reaches the database
or a response that either cannot hold.

- Ids, offsets, page keys and attempts in paths and queries are whole numbers the
  database's id columns can hold (``Id``, ``IdQuery``, ``Offset``, ``BeforeId``, ...):
  above that, SQLite raises ``OverflowError`` and PostgreSQL "integer out of range",
  which were 500s.
- JSON bodies are strict JSON (``StrictJSONRoute``): no ``NaN``/``Infinity``, no number
  too large for a float (``1e999``), no lone UTF-16 surrogate (``"\\ud800"``), none of
  which a database or a JSON response can hold; path and query values hold no NUL
  (``%00``), which PostgreSQL refuses in text (body fields stored as text are
  ``schemas.StoredText``).
- A validation error echoes the input that failed, made JSON-safe first
  (:func:`validation_error_response`): echoing ``inf`` or a lone surrogate made the
  error itself a 500.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Coroutine, Mapping
from typing import Annotated, Any

from fastapi import Header, Path, Query, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from pydantic import BeforeValidator

from ..schemas import MAX_INT

#: The largest id: ids are INTEGER columns, 32 bits on PostgreSQL (SQLite's are 64).
MAX_ID = MAX_INT
_ID_TEXT = f"a whole number from 1 to {MAX_ID}"

#: A row's id in a path: ``job_id: Id``.
Id = Annotated[int, Path(ge=1, le=MAX_ID, description=f"The id, {_ID_TEXT}")]
#: An id in a query string (``attempt=2``).
IdQuery = Annotated[int, Query(ge=1, le=MAX_ID, description=_ID_TEXT)]
#: An optional id in a query string (``?job_id=7``).
OptionalIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID, description=_ID_TEXT)]
#: A campaign, dataset or robot-set name in a path (``benchmark_api.Label``'s rule).
LabelPath = Annotated[
    str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
]
#: A count of rows to skip, or an id to start after: 0 or more, at most ``MAX_ID``.
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]


def _page_key(value: object) -> object:
    """A ``before_id`` as text, checked here so that the 422 says what to send (a bare
    integer check says only "a valid integer" or "less than or equal to ...")."""
    if value is None or isinstance(value, int):
        return value
    text = str(value).strip()
    if re.fullmatch(r"[0-9]{1,10}", text) and 1 <= int(text) <= MAX_ID:
        return int(text)
    raise ValueError(
        f"before_id must be {_ID_TEXT}: send the next_before_id of the page before, or no "
        "before_id for the newest jobs"
    )


#: Keyset paging: only rows with a smaller id (``?before_id=`` a page's ``next_before_id``).
BeforeId = Annotated[
    int | None,
    BeforeValidator(_page_key),
    Query(
        ge=1,
        le=MAX_ID,
        description="Only jobs with a smaller id: the next_before_id of the page before",
    ),
]
#: An event id in the ``Last-Event-ID`` header an EventSource sends when it reconnects.
LastEventId = Annotated[
    int | None,
    Header(
        ge=0,
        le=MAX_ID,
        description="The last event seen (EventSource reconnects): only later ones are sent",
    ),
]


# -- strict JSON bodies -------------------------------------------------------------------


class _NotStrictJSON(ValueError):
    pass


def _reject_constant(name: str) -> Any:
    raise _NotStrictJSON(f"{name} is not a JSON number: send a finite number (or null)")


def _finite_float(text: str) -> float:
    value = float(text)
    if math.isinf(value):
        raise _NotStrictJSON(f"the number {text[:40]} is too large: send a finite number")
    return value


_SURROGATE = re.compile("[\ud800-\udfff]")


def _find_surrogate(value: Any) -> str | None:
    """The first string (or key) in ``value`` that holds a lone surrogate, if any."""
    if isinstance(value, str):
        return value if _SURROGATE.search(value) else None
    if isinstance(value, list):
        for item in value:
            if (found := _find_surrogate(item)) is not None:
                return found
    elif isinstance(value, dict):
        for key, item in value.items():
            if (found := _find_surrogate(key) or _find_surrogate(item)) is not None:
                return found
    return None


def parse_strict_json(body: bytes) -> Any:
    """``json.loads`` that refuses what RFC 8259 refuses and a database cannot store.

    Raises :class:`json.JSONDecodeError` (FastAPI answers 422 ``json_invalid``), whose
    message says what to change."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as error:
        raise json.JSONDecodeError(
            f"the body is not UTF-8 (byte {error.start}): send JSON encoded as UTF-8",
            body.decode("utf-8", "replace"),
            error.start,
        ) from None
    try:
        value = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except json.JSONDecodeError:
        raise
    except _NotStrictJSON as error:
        raise json.JSONDecodeError(str(error), text, 0) from None
    except ValueError as error:  # an integer of more than 4300 digits
        raise json.JSONDecodeError(f"{error}: send a smaller number", text, 0) from None
    found = _find_surrogate(value)
    if found is not None:
        shown = found.encode("utf-8", "backslashreplace").decode()[:60]
        raise json.JSONDecodeError(
            f"the string '{shown}' holds a lone UTF-16 surrogate (an unpaired \\ud800-\\udfff "
            "escape): send valid Unicode",
            text,
            0,
        )
    return value


class _StrictJSONRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = parse_strict_json(await self.body())
        return self._json


def _nul_errors(request: Request, query_names: frozenset[str]) -> list[dict[str, Any]]:
    """Path values and the route's query values holding NUL (``%00``): PostgreSQL refuses
    it in text (a query parameter the route does not take is ignored anyway)."""
    found = [("path", k, v) for k, v in request.path_params.items() if "\x00" in str(v)]
    found += [
        ("query", k, v)
        for k, v in request.query_params.multi_items()
        if k in query_names and "\x00" in v
    ]
    return [
        {
            "type": "string_nul",
            "loc": (where, name),
            "msg": "must not contain NUL characters (%00)",
            "input": value,
        }
        for where, name, value in found
    ]


def _query_names(dependant: Any) -> frozenset[str]:
    """The query parameters of a route and of its dependencies."""
    names: set[str] = set()
    pending = [dependant]
    while pending:
        current = pending.pop()
        names.update(param.alias for param in current.query_params)
        pending.extend(current.dependencies)
    return frozenset(names)


class StrictJSONRoute(APIRoute):
    """Routes whose JSON bodies are parsed by :func:`parse_strict_json`, and whose path
    and query values hold no NUL: pass as ``APIRouter(route_class=StrictJSONRoute)``."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        query_names = _query_names(self.dependant)

        async def strict_handler(request: Request) -> Response:
            errors = _nul_errors(request, query_names)
            if errors:
                raise RequestValidationError(errors)
            return await handler(_StrictJSONRequest(request.scope, request.receive))

        return strict_handler


# -- validation errors --------------------------------------------------------------------


#: How deep a 422 echoes the refused input: a body nested thousands of levels deep (JSON
#: allows it) must not overflow the stack of the answer that refuses it.
MAX_ECHO_DEPTH = 20
#: What stands for the input below that depth.
ECHO_CUT = "…"


def json_safe(value: Any, depth: int = 0) -> Any:
    """``value`` with everything a JSON response cannot hold made printable: non-finite
    floats as text, lone surrogates and undecodable bytes as escapes, other objects as
    their ``str``, and nothing below :data:`MAX_ECHO_DEPTH` levels."""
    if depth > MAX_ECHO_DEPTH:
        return ECHO_CUT
    if value is None or isinstance(value, bool | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, str):
        if _SURROGATE.search(value):
            return value.encode("utf-8", "backslashreplace").decode()
        return value
    if isinstance(value, bytes | bytearray):
        return bytes(value).decode("utf-8", "backslashreplace")
    if isinstance(value, Mapping):
        return {str(json_safe(k)): json_safe(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v, depth + 1) for v in value]
    try:
        return json_safe(jsonable_encoder(value), depth + 1)
    except Exception:
        return str(value)


def _error_entry(error: Mapping[str, Any]) -> dict[str, Any]:
    entry = dict(error)
    if entry.get("type") == "json_invalid":
        # FastAPI's message is only "JSON decode error"; the reason says what to fix.
        reason = (entry.get("ctx") or {}).get("error")
        if reason:
            entry["msg"] = f"JSON decode error: {reason}"
    return {str(k): json_safe(v) for k, v in entry.items()}


def validation_error_response(error: RequestValidationError) -> JSONResponse:
    """422 with FastAPI's list of errors (``loc``, ``msg``, ``input``), always JSON."""
    return JSONResponse(
        status_code=422, content={"detail": [_error_entry(e) for e in error.errors()]}
    )
