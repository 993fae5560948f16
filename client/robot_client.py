"""The robot worker's client of the internal API (``/api/v1/internal``).

Every call carries the robot's own token, which can act only on jobs dispatched to
that robot. One method per endpoint::

    robot = RobotClient("http://server:8000", token)
    robot.register("sim")                       -> RobotStatus
    robot.heartbeat()                           -> RobotStatus (cancel_requested)
    robot.claim_job(job_id)                     -> ClaimedJob   (409: ApiError)
    robot.report_state(job_id, "running")
    robot.report_progress(job_id, episode, step, episode_length, episode_return, summary)
    robot.report_logs(job_id, ["line", ...])
    robot.report_self_test(job_id, passed, summary, checks)
    robot.upload_artifact(job_id, attempt, path) -> StoredArtifact

``base_url`` may be the server's root (``http://server:8000``) or already end in
``/api/v1``. The types here mirror the server's schemas; the client imports none of
the server's code.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import httpx
from pydantic import BaseModel, ConfigDict

from .http import DEFAULT_RETRY, DEFAULT_TIMEOUT, HttpClient, RetryPolicy

API_PREFIX = "/api/v1"
_CHUNK = 1 << 20

ClockName = Literal["realtime", "fast"]
StateName = Literal[
    "queued",
    "preparing",
    "running",
    "self_test",
    "succeeded",
    "failed",
    "host_error",
    "cancelled",
    "timed_out",
]


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class RobotStatus(_Answer):
    """The answer to a registration or heartbeat."""

    robot: str
    state: str
    job_id: int | None
    #: the robot's current job was cancelled by its user: stop it safely
    cancel_requested: bool


class ClaimedJob(_Answer):
    """A job this robot claimed: what to run."""

    id: int
    task: str
    repository: str
    ref: str
    n_episodes: int
    episode_length: int | None
    clock: ClockName
    attempt: int
    wall_time_s: float
    robot_id: int


class StoredArtifact(_Answer):
    name: str
    size: int
    sha256: str


def api_base(base_url: str) -> str:
    base = base_url.rstrip("/")
    return base if base.endswith(API_PREFIX) else base + API_PREFIX


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _chunks(path: Path) -> Iterator[bytes]:
    with path.open("rb") as handle:
        yield from iter(lambda: handle.read(_CHUNK), b"")


class RobotClient:
    """Typed calls of the internal API with one robot's token."""

    def __init__(
        self,
        base_url: str,
        token: str,
        *,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        retry: RetryPolicy = DEFAULT_RETRY,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.http = HttpClient(
            api_base(base_url), token, timeout=timeout, retry=retry, transport=transport
        )

    @property
    def base_url(self) -> str:
        return self.http.base_url

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> RobotClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- the robot ---------------------------------------------------------------
    def register(self, backend: str = "sim") -> RobotStatus:
        """Announce the worker (at its start); a repeat is harmless."""
        response = self.http.request(
            "POST", "/internal/robots/register", json={"backend": backend}, safe_to_retry=True
        )
        return RobotStatus.model_validate(response.json())

    def heartbeat(self) -> RobotStatus:
        response = self.http.request("POST", "/internal/robots/heartbeat", safe_to_retry=True)
        return RobotStatus.model_validate(response.json())

    def report_self_test(
        self,
        job_id: int | None,
        passed: bool,
        summary: str,
        checks: list[dict[str, Any]],
    ) -> None:
        """A failed self-test takes the robot out of service (server-side)."""
        params = {} if job_id is None else {"job_id": job_id}
        self.http.request(
            "POST",
            "/internal/robots/self-test",
            params=params,
            json={"passed": passed, "summary": summary, "checks": checks},
        )

    # -- its jobs ------------------------------------------------------------------
    def claim_job(self, job_id: int) -> ClaimedJob:
        """Start the job (queued -> preparing). 409 when it is not claimable: already
        started (a redelivered message), cancelled, or not dispatched to this robot.

        Not retried here: after a lost answer a repeat gets 409 although the first try
        may have claimed it; the caller decides (see ``queue_worker``).
        """
        response = self.http.request("POST", f"/internal/jobs/{job_id}/claim")
        return ClaimedJob.model_validate(response.json())

    def report_state(
        self,
        job_id: int,
        state: StateName,
        message: str | None = None,
        commit: str | None = None,
        results: dict[str, Any] | None = None,
    ) -> None:
        """Safe to repeat: the server ignores a report of the state the job is in."""
        body: dict[str, Any] = {"state": state, "message": message}
        if commit is not None:
            body["commit"] = commit
        if results is not None:
            body["results"] = results
        self.http.request("POST", f"/internal/jobs/{job_id}/state", json=body, safe_to_retry=True)

    def report_progress(
        self,
        job_id: int,
        episode: int,
        step: int,
        episode_length: int,
        episode_return: float | None = None,
        summary: dict[str, Any] | None = None,
    ) -> None:
        body: dict[str, Any] = {
            "episode": episode,
            "step": step,
            "episode_length": episode_length,
            "episode_return": episode_return,
            "summary": summary,
        }
        self.http.request("POST", f"/internal/jobs/{job_id}/progress", json=body)

    def report_logs(self, job_id: int, lines: list[str]) -> None:
        self.http.request("POST", f"/internal/jobs/{job_id}/logs", json={"lines": lines})

    def upload_artifact(
        self, job_id: int, attempt: int, path: Path, name: str | None = None
    ) -> StoredArtifact:
        """Stream ``path`` to the server with its sha256; the server checks it (422 on a
        mismatch). A PUT: repeating it replaces the same file."""
        name = name or path.name
        sha256 = file_sha256(path)
        response = self.http.request(
            "PUT",
            f"/internal/jobs/{job_id}/artifacts/{name}",
            params={"attempt": attempt},
            content=lambda: _chunks(path),
            headers={
                "X-Checksum-Sha256": sha256,
                "Content-Type": "application/octet-stream",
                "Content-Length": str(path.stat().st_size),
            },
            timeout=httpx.Timeout(60.0, connect=5.0, read=300.0, write=300.0),
        )
        return StoredArtifact.model_validate(response.json())
