"""The robot worker's client of the internal API (``/api/v1/internal``).

Every call carries the robot's own token, which can act only on jobs dispatched to
that robot. One typed method per endpoint; requests are built and answers parsed with
the contract's own classes (:mod:`~trifinger_cluster.policy_interface.protocol.robot_api`)::

    robot = RobotClient("http://server:8000", token)
    robot.register("sim")                       -> HeartbeatAnswer (cancel flag, commands)
    robot.heartbeat()                           -> HeartbeatAnswer
    robot.ack_command(command_id, result)
    robot.expected_jobs(name)                   -> ExpectedJobs (the next jobs, a guess)
    robot.claim_job(job_id)                     -> JobClaimed   (409: ApiError)
    robot.claim_next(name)                      -> NextJobClaimed (the job after this one)
    robot.report_state(job_id, JobStatus.RUNNING)
    robot.report_progress(job_id, episode, step, episode_length, episode_return, summary)
    robot.report_logs(job_id, ["line", ...])
    robot.report_self_test(passed, summary, checks, job_id=... | command_id=...)
    robot.upload_artifact(job_id, attempt, path) -> ArtifactStored

Each request is sent once: this client does not retry (``NO_RETRY``). The worker
retries at one level, its own (``worker/delivery.py``), with the patience each report
deserves. A request the server would refuse for its form (a field out of range) is
refused here, as the same :class:`ApiError` 422, without being sent.

``base_url`` may be the server's root (``http://server:8000``) or already end in the
API prefix.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel, ValidationError

from trifinger_cluster.policy_interface.protocol.names import API_PREFIX, JobStatus, VideoState
from trifinger_cluster.policy_interface.protocol.robot_api import (
    ArtifactStored,
    CommandAck,
    ExpectedJobs,
    HeartbeatAnswer,
    JobClaimed,
    LogReport,
    NextJobClaimed,
    ProgressReport,
    RobotRegister,
    SelfTestReportIn,
    StateReport,
    VideoReport,
)

from .http import DEFAULT_TIMEOUT, NO_RETRY, ApiError, HttpClient, RetryPolicy

_CHUNK = 1 << 20
#: An upload may take long to send and to be checked (its sha256) by the server.
_UPLOAD_TIMEOUT = httpx.Timeout(60.0, connect=5.0, read=300.0, write=300.0)

_Request = TypeVar("_Request", bound=BaseModel)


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
        retry: RetryPolicy = NO_RETRY,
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

    def _body(self, model: type[_Request], path: str, **fields: Any) -> dict[str, Any]:
        """``fields`` as the JSON of ``model``; a 422 :class:`ApiError` (unsent) when
        the server would refuse them."""
        try:
            request = model(**fields)
        except ValidationError as error:
            detail = error.errors(include_url=False, include_context=False, include_input=False)
            raise ApiError(422, detail, "POST", self.http.url_of(path)) from None
        document: dict[str, Any] = request.model_dump(mode="json")
        return document

    def _post(
        self,
        path: str,
        body: dict[str, Any] | None = None,
        *,
        params: dict[str, int] | None = None,
        timeout: httpx.Timeout | float | None = None,
    ) -> httpx.Response:
        return self.http.request("POST", path, json=body, params=params, timeout=timeout)

    # -- the robot ---------------------------------------------------------------
    def register(
        self, backend: str = "sim", *, timeout: httpx.Timeout | float | None = None
    ) -> HeartbeatAnswer:
        """Announce the worker (at its start); a repeat is harmless."""
        path = "/internal/robots/register"
        body = self._body(RobotRegister, path, backend=backend)
        return HeartbeatAnswer.model_validate(self._post(path, body, timeout=timeout).json())

    def heartbeat(self, *, timeout: httpx.Timeout | float | None = None) -> HeartbeatAnswer:
        """The robot is alive; the answer carries its job's cancel flag and the
        operators' commands not acknowledged yet."""
        response = self._post("/internal/robots/heartbeat", timeout=timeout)
        return HeartbeatAnswer.model_validate(response.json())

    def ack_command(self, command_id: int, result: dict[str, Any] | None) -> None:
        """The worker ran (or refused) an operator's command: it is not sent again."""
        path = f"/internal/robots/commands/{command_id}/ack"
        self._post(path, self._body(CommandAck, path, result=result))

    def expected_jobs(self, robot_name: str, limit: int = 2) -> ExpectedJobs:
        """The queued jobs this robot is expected to run next, most likely first (empty
        when nothing is queued for it): the worker builds them ahead (prefetch)."""
        response = self.http.request(
            "GET", f"/internal/robots/{robot_name}/next", params={"limit": limit}
        )
        return ExpectedJobs.model_validate(response.json())

    def report_self_test(
        self,
        passed: bool,
        summary: str,
        checks: list[dict[str, Any]],
        *,
        job_id: int | None = None,
        command_id: int | None = None,
    ) -> None:
        """After a job (``job_id``) or for an operator's command (``command_id``). A
        failed self-test takes the robot out of service (server-side)."""
        path = "/internal/robots/self-test"
        params = {
            name: value
            for name, value in (("job_id", job_id), ("command_id", command_id))
            if value is not None
        }
        body = self._body(SelfTestReportIn, path, passed=passed, summary=summary, checks=checks)
        self._post(path, body, params=params)

    # -- its jobs ------------------------------------------------------------------
    def claim_job(self, job_id: int) -> JobClaimed:
        """Start the job (queued -> preparing). 409 when it is not claimable: already
        started (a redelivered message), cancelled, or not dispatched to this robot.
        After a lost answer a repeat gets 409 although the first try may have claimed
        it; the caller decides (``worker/claims.py``)."""
        return JobClaimed.model_validate(self._post(f"/internal/jobs/{job_id}/claim").json())

    def claim_next(self, robot_name: str) -> NextJobClaimed:
        """Claim the job this busy robot runs after its current one (queued ->
        preparing), to prepare it while the current job ends; asking again answers the
        same job. ``job`` is None when there is none to claim (``reason`` says why)."""
        response = self._post(f"/internal/robots/{robot_name}/claim-next")
        return NextJobClaimed.model_validate(response.json())

    def report_state(
        self,
        job_id: int,
        state: JobStatus,
        message: str | None = None,
        commit: str | None = None,
        results: dict[str, Any] | None = None,
    ) -> None:
        """Safe to repeat: the server ignores a report of the state the job is in."""
        path = f"/internal/jobs/{job_id}/state"
        body = self._body(
            StateReport, path, state=state, message=message, commit=commit, results=results
        )
        self._post(path, body)

    def report_progress(
        self,
        job_id: int,
        episode: int,
        step: int,
        episode_length: int,
        episode_return: float | None = None,
        summary: dict[str, Any] | None = None,
    ) -> None:
        path = f"/internal/jobs/{job_id}/progress"
        body = self._body(
            ProgressReport,
            path,
            episode=episode,
            step=step,
            episode_length=episode_length,
            episode_return=episode_return,
            summary=summary,
        )
        self._post(path, body)

    def report_video(self, job_id: int, attempt: int, state: VideoState, message: str = "") -> None:
        """Where the rendering of an ended job's videos stands; repeating the last report
        is a no-op."""
        path = f"/internal/jobs/{job_id}/video"
        self._post(
            path, self._body(VideoReport, path, attempt=attempt, state=state, message=message)
        )

    def report_logs(self, job_id: int, lines: list[str]) -> None:
        path = f"/internal/jobs/{job_id}/logs"
        self._post(path, self._body(LogReport, path, lines=lines))

    def download_artifact(self, job_id: int, attempt: int, name: str, path: Path) -> Path:
        """A file of one of this robot's jobs into ``path`` (written whole, then renamed),
        checked against the sha256 the server sends."""
        partial = path.with_name(path.name + ".partial")
        digest = hashlib.sha256()
        try:
            with (
                self.http.stream(
                    "GET",
                    f"/internal/jobs/{job_id}/artifacts/{name}",
                    params={"attempt": attempt},
                    timeout=_UPLOAD_TIMEOUT,
                ) as response,
                partial.open("wb") as handle,
            ):
                expected = response.headers.get("X-Checksum-Sha256", "")
                for chunk in response.iter_bytes(_CHUNK):
                    digest.update(chunk)
                    handle.write(chunk)
            if expected and digest.hexdigest() != expected.lower():
                raise OSError(
                    f"{name} of job {job_id}: sha256 {digest.hexdigest()}, the server's {expected}"
                )
            partial.replace(path)
        finally:
            partial.unlink(missing_ok=True)
        return path

    def upload_artifact(
        self, job_id: int, attempt: int, path: Path, name: str | None = None
    ) -> ArtifactStored:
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
            timeout=_UPLOAD_TIMEOUT,
        )
        return ArtifactStored.model_validate(response.json())
