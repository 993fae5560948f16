"""The researcher's Python client of the public API (``/api/v1``): one method per operation,
typed answers, waiting by the job's event stream, and resumable, verified downloads.

    from trifinger_cluster.client.api import TrifingerClient

    with TrifingerClient("https://cluster.example.org", token="tfr_...") as client:
        jobs = [
            client.submit_job("https://github.com/me/policy", ref, "push", n_episodes=1)
            for ref in seeds
        ]
        finished = [client.wait(j.id) for j in jobs]          # streams events, no polling
        results = [client.results(j.id) for j in finished]     # results.json of each job
        client.download(jobs[0].id, "episodes.hdf5", "out/")   # resumes, checks sha256
        print(client.job_page_url(jobs[0].id))                 # its page on the dashboard
        if client.wait_videos(jobs[0].id, timeout=600).video_state == "ready":
            client.download(jobs[0].id, "episode-000.mp4", "out/")

``TrifingerClient.from_config()`` reads the URL and token as the CLI does (environment,
then ``trifinger-submit login``'s config file).

Retries: reads (GET) are retried on transport errors and 5xx by :class:`HttpClient`; a
submission or cancel (POST) is sent once, because repeating it after a lost answer could
submit twice. The event stream reconnects with ``Last-Event-ID`` and so misses nothing;
a download resumes with ``Range`` from the bytes it already has.

Why one file of about 770 lines: it is one class with one short method per API
operation (the answers' models are the contract's, ``policy_interface/protocol``), so a
researcher reads the whole client surface on one page of contents.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    CampaignPublic as Campaign,
)
from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    CampaignSummary,
    Comparison,
    LeaderboardIndexEntry,
    LeaderboardMetric,
    LeaderboardPublic,
    SeedSubmission,
    TaskTablePublic,
)
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import (
    ACTIVE_STATES,
    API_PREFIX,
    FINAL_STATES,
    JOB_PAGE_PATH,
    ClockMode,
    JobStatus,
    TaskName,
    VideoState,
)
from trifinger_cluster.policy_interface.protocol.researcher_api import ArtifactPublic as Artifact
from trifinger_cluster.policy_interface.protocol.researcher_api import (
    ArtifactsPublic,
    EvaluationState,
    JobSubmitted,
    JobTimeline,
    MetricSummary,
    Progress,
    RobotsPublic,
    TimelineEntry,
    TrialStatus,
)
from trifinger_cluster.policy_interface.protocol.researcher_api import AttemptPublic as Attempt
from trifinger_cluster.policy_interface.protocol.researcher_api import (
    EvaluationPublic as Evaluation,
)
from trifinger_cluster.policy_interface.protocol.researcher_api import EventPublic as JobEvent
from trifinger_cluster.policy_interface.protocol.researcher_api import JobPublic as Job
from trifinger_cluster.policy_interface.protocol.researcher_api import JobsPublic as JobList
from trifinger_cluster.policy_interface.protocol.researcher_api import RobotPublic as Robot
from trifinger_cluster.policy_interface.protocol.researcher_api import TrialPublic as Trial

from .collections_client import CollectionsClient
from .http import DEFAULT_RETRY, DEFAULT_TIMEOUT, ApiError, HttpClient, RetryPolicy
from .http import ServerUnreachable as ServerUnreachable

log = logging.getLogger(__name__)

_CHUNK = 1 << 16

__all__ = [
    # re-exported from the contract, so that client code needs one import
    "ACTIVE_STATES",
    "FINAL_STATES",
    "ApiError",
    "Artifact",
    "Attempt",
    "Campaign",
    "CampaignSummary",
    "ChecksumMismatch",
    "ClockMode",
    "Comparison",
    "DownloadResult",
    "Evaluation",
    "EvaluationState",
    "Job",
    "JobEvent",
    "JobList",
    "JobStatus",
    "JobSubmitted",
    "JobTimeline",
    "LeaderboardMetric",
    "LeaderboardPublic",
    "MetricSummary",
    "Progress",
    "Robot",
    "ServerUnreachable",
    "TaskName",
    "TaskTablePublic",
    "TimelineEntry",
    "Trial",
    "TrialStatus",
    "TrifingerClient",
    "VideoState",
    "WaitTimeout",
    "job_page_url",
    "server_root",
]

#: how often :meth:`TrifingerClient.wait_videos` asks for the job again
VIDEO_POLL_S = 2.0


class WaitTimeout(TimeoutError):
    """``wait`` gave up: the job had not ended within ``timeout`` seconds."""

    def __init__(self, job_id: int, timeout: float) -> None:
        super().__init__(f"job {job_id} has not ended after {timeout:g} s")
        self.job_id = job_id
        self.timeout = timeout


class ChecksumMismatch(Exception):
    """A downloaded file's sha256 differs from the server's; the file was deleted."""

    def __init__(self, name: str, expected: str, actual: str) -> None:
        super().__init__(
            f"{name}: sha256 {actual} does not match the server's {expected}; "
            "the partial file was deleted, download again"
        )
        self.name = name
        self.expected = expected
        self.actual = actual


# -- answers ------------------------------------------------------------------------------
# The server's answers are the contract's models, the very classes it serves them as,
# imported above under the client's names (``Job`` is ``JobPublic``, ``JobEvent`` is
# ``EventPublic``, ...). A download's outcome is the client's own.


@dataclass(frozen=True)
class DownloadResult:
    path: Path
    size: int
    sha256: str
    #: bytes already on disk from an earlier, interrupted try (0: a fresh download)
    resumed_from: int
    #: the file was there and verified already: nothing was fetched
    skipped: bool = False


def api_base(url: str) -> str:
    base = url.rstrip("/")
    return base if base.endswith(API_PREFIX) else base + API_PREFIX


def server_root(url: str) -> str:
    """The server's root, whether ``url`` is the root or ends in ``/api/v1``."""
    return url.rstrip("/").removesuffix(API_PREFIX).rstrip("/")


def job_page_url(url: str, job_id: int) -> str:
    """The dashboard's page of a job (``<server>/dashboard/jobs/<id>``) for the server at
    ``url`` (its root, or its API under ``/api/v1``)."""
    return server_root(url) + str(JOB_PAGE_PATH).format(job_id=job_id)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _parse_sse(lines: Iterator[str]) -> Iterator[tuple[str | None, str, str]]:
    """(id, event, data) of each server-sent event (the W3C format; comments skipped)."""
    event_id: str | None = None
    kind = "message"
    data: list[str] = []
    for line in lines:
        if line == "":
            if data:
                yield event_id, kind, "\n".join(data)
            event_id, kind, data = None, "message", []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if field == "id":
            event_id = value
        elif field == "event":
            kind = value
        elif field == "data":
            data.append(value)


class TrifingerClient(CollectionsClient):
    """Typed calls of the public API with a researcher's token.

    ``url`` is the server's root (``https://cluster.example.org``) or ends in ``/api/v1``.
    """

    def __init__(
        self,
        url: str,
        token: str | None,
        *,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        retry: RetryPolicy = DEFAULT_RETRY,
        transport: httpx.BaseTransport | None = None,
        reconnect_delay_s: float = 0.5,
        max_reconnects: int = 20,
    ) -> None:
        self.url = url.rstrip("/")
        self.http = HttpClient(
            api_base(url), token, timeout=timeout, retry=retry, transport=transport
        )
        self.reconnect_delay_s = reconnect_delay_s
        self.max_reconnects = max_reconnects

    @classmethod
    def from_config(
        cls, url: str | None = None, token: str | None = None, **kwargs: Any
    ) -> TrifingerClient:
        """URL and token as the CLI finds them: arguments, environment, config file."""
        from .config import resolve

        found = resolve(url, token)
        return cls(found.url, found.token, **kwargs)

    @property
    def base_url(self) -> str:
        return self.http.base_url

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> TrifingerClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- jobs ---------------------------------------------------------------------------
    def submit_job(
        self,
        repository: str,
        ref: str,
        task: TaskName,
        *,
        n_episodes: int | None = None,
        robot: str | None = None,
        episode_length: int | None = None,
        clock: ClockMode = ClockMode.REALTIME,
        action_noise: ActionNoise | None = None,
        record_images: bool = False,
        video: bool | None = None,
    ) -> JobSubmitted:
        """Queue a job (sent once: not retried, so it cannot be submitted twice).

        ``video``: render episode videos after the job (True), or not (False); None lets
        the server decide (videos for jobs of at most
        ``job_options.VIDEO_DEFAULT_MAX_EPISODES`` episodes)."""
        body: dict[str, Any] = {"repository": repository, "ref": ref, "task": task}
        body["clock"] = clock
        if action_noise is not None:
            body["action_noise"] = action_noise.model_dump()
        if record_images:
            body["record_images"] = True
        if video is not None:
            body["video"] = video
        if n_episodes is not None:
            body["n_episodes"] = n_episodes
        if robot is not None:
            body["robot"] = robot
        if episode_length is not None:
            body["episode_length"] = episode_length
        response = self.http.request("POST", "/jobs", json=body)
        return JobSubmitted.model_validate(response.json())

    def list_jobs(
        self,
        state: JobStatus | str | None = None,
        user: str | None = None,
        offset: int = 0,
        limit: int = 50,
        *,
        before_id: int | None = None,
    ) -> JobList:
        """One page of jobs, newest first: the ``limit`` newest, or (``before_id``) the
        ``limit`` newest older than that job; the answer's ``next_before_id`` asks for
        the page after it. ``offset`` skips that many first (it shifts when new jobs
        arrive: :meth:`iter_jobs` pages by ``before_id`` instead)."""
        params: dict[str, str | int] = {"limit": limit}
        if offset:
            params["offset"] = offset
        if before_id is not None:
            params["before_id"] = before_id
        if state is not None:
            params["state"] = state
        if user is not None:
            params["user"] = user
        return JobList.model_validate(self.http.request("GET", "/jobs", params=params).json())

    def iter_jobs(
        self, state: JobStatus | str | None = None, user: str | None = None, page_size: int = 500
    ) -> Iterator[Job]:
        """Every job (newest first), page by page: each job once, even while new jobs
        arrive (they are newer than the first page and so not in this listing)."""
        before_id: int | None = None
        while True:
            page = self.list_jobs(state, user, limit=page_size, before_id=before_id)
            yield from page.data
            if page.next_before_id is None or not page.data:
                return
            before_id = page.next_before_id

    def get_job(self, job_id: int) -> Job:
        return Job.model_validate(self.http.request("GET", f"/jobs/{job_id}").json())

    def job_timeline(self, job_id: int) -> JobTimeline:
        """The states the job went through, with how long it was in each, then its
        videos' steps."""
        answer = self.http.request("GET", f"/jobs/{job_id}/timeline")
        return JobTimeline.model_validate(answer.json())

    def job_page_url(self, job_id: int) -> str:
        """The job's page on the dashboard: its timeline, episodes, latency, videos."""
        return job_page_url(self.url, job_id)

    def request_videos(self, job_id: int) -> Job:
        """Render an ended job's videos now (it has none: more than 8 episodes,
        ``video=False``, or they were unavailable): the robot that ran it renders them
        from the job's log. Then :meth:`wait_videos`."""
        return Job.model_validate(self.http.request("POST", f"/jobs/{job_id}/videos").json())

    def wait_videos(
        self, job_id: int, timeout: float | None = None, poll_s: float | None = None
    ) -> Job:
        """Ask for the job every ``poll_s`` seconds (default :data:`VIDEO_POLL_S`) until
        its videos are settled (``video_state`` off, ready or unavailable: the job has
        ended, and the robot has rendered them or given up), or ``timeout`` seconds have
        passed; returns the job as last seen (check ``video_state.is_settled``). The
        videos come after the job's end, so its event stream has ended before them."""
        deadline = None if timeout is None else time.monotonic() + timeout
        poll_s = VIDEO_POLL_S if poll_s is None else poll_s
        job = self.get_job(job_id)
        while not job.video_state.is_settled:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            time.sleep(poll_s if left is None else min(poll_s, left))
            job = self.get_job(job_id)
        return job

    def cancel_job(self, job_id: int) -> Job:
        """A queued job is cancelled at once; a running one stops at the worker's next
        heartbeat (``wait`` for it). 409 if it has ended already."""
        return Job.model_validate(self.http.request("POST", f"/jobs/{job_id}/cancel").json())

    # -- events -------------------------------------------------------------------------
    def events(
        self,
        job_id: int,
        *,
        after: int = 0,
        follow: bool = True,
        timeout: float | None = None,
        idle_s: float = 1.5,
    ) -> Iterator[JobEvent]:
        """The job's events from the server-sent event stream, oldest first.

        ``follow``: until the job ends (the ``end`` event, yielded last); otherwise only
        the events there are now (an ended job's, up to its ``end``; a running job's
        until the stream is silent for ``idle_s``).
        A dropped connection is reopened with ``Last-Event-ID``, so nothing is missed or
        repeated. ``timeout``: :class:`WaitTimeout` after that many seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        if not follow and self.get_job(job_id).state.is_final:
            # an ended job's stream ends with "end" by itself: read to it, never cut off
            # by ``idle_s``, which a slow server (a loaded machine) hits before the end
            follow = True
        last_id = after
        failures = 0
        connected = False
        while True:
            read_s = 30.0 if follow else idle_s  # the server sends a keep-alive every 15 s
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise WaitTimeout(job_id, timeout or 0.0)
                read_s = max(0.05, min(read_s, remaining))
            headers = {"Accept": "text/event-stream", "Last-Event-ID": str(last_id)}
            try:
                with self.http.stream(
                    "GET",
                    f"/jobs/{job_id}/events",
                    params={"after": last_id},
                    headers=headers,
                    timeout=httpx.Timeout(10.0, connect=5.0, read=read_s),
                ) as response:
                    connected = True
                    for event_id, kind, data in _parse_sse(response.iter_lines()):
                        failures = 0
                        document = json.loads(data) if data else {}
                        if kind == "end":
                            yield JobEvent(id=None, kind="end", data=document)
                            return
                        event = JobEvent.model_validate(document)
                        if event_id is not None and event_id.isdigit():
                            last_id = int(event_id)
                        elif event.id is not None:
                            last_id = event.id
                        yield event
                        if deadline is not None and time.monotonic() > deadline:
                            raise WaitTimeout(job_id, timeout or 0.0)
            except httpx.ReadTimeout:
                if not follow:
                    return
                if deadline is not None and time.monotonic() >= deadline:
                    raise WaitTimeout(job_id, timeout or 0.0) from None
                # silent for 30 s although the server sends keep-alives: reconnect
                failures += 1
            except ServerUnreachable:
                failures += 1
                # never connected: the URL is wrong or the server is down; say so soon
                if failures > self.max_reconnects or (not connected and failures >= 3):
                    raise
            except httpx.TransportError as error:  # the connection dropped mid-stream
                log.info("event=events_reconnect job=%s after=%s cause=%r", job_id, last_id, error)
                failures += 1
            except ApiError as error:
                if error.status_code in (500, 502, 503, 504) and failures < self.max_reconnects:
                    failures += 1
                else:
                    raise
            else:
                if not follow:
                    return
                failures += 1  # the stream ended without "end": reconnect
            if failures > self.max_reconnects:
                raise ServerUnreachable(
                    "GET", self.http.url_of(f"/jobs/{job_id}/events"), "the event stream dropped"
                )
            time.sleep(min(self.reconnect_delay_s * failures, 5.0))

    def wait(
        self,
        job_id: int,
        on_event: Callable[[JobEvent], None] | None = None,
        timeout: float | None = None,
    ) -> Job:
        """Block until the job ends; returns the finished job. ``on_event`` sees every
        event on the way. Streams the job's events: no polling. :class:`WaitTimeout`
        after ``timeout`` seconds (the job keeps running)."""
        for event in self.events(job_id, timeout=timeout):
            if on_event is not None:
                on_event(event)
        return self.get_job(job_id)

    def logs(self, job_id: int) -> list[str]:
        """The job's log lines so far."""
        return [
            str(e.data.get("line", ""))
            for e in self.events(job_id, follow=False)
            if e.kind == "log"
        ]

    # -- artifacts ----------------------------------------------------------------------
    def list_artifacts(self, job_id: int, attempt: int | None = None) -> list[Artifact]:
        params = {} if attempt is None else {"attempt": attempt}
        response = self.http.request("GET", f"/jobs/{job_id}/artifacts", params=params)
        artifacts: list[Artifact] = ArtifactsPublic.model_validate(response.json()).data
        return artifacts

    def read_artifact(self, job_id: int, name: str, attempt: int | None = None) -> bytes:
        """A small artifact's content, verified against its sha256."""
        params = {} if attempt is None else {"attempt": attempt}
        response = self.http.request("GET", f"/jobs/{job_id}/artifacts/{name}", params=params)
        expected = response.headers.get("x-checksum-sha256")
        actual = hashlib.sha256(response.content).hexdigest()
        if expected and expected != actual:
            raise ChecksumMismatch(name, expected, actual)
        return response.content

    def results(self, job_id: int) -> dict[str, Any]:
        """The job's ``results.json``: task, robot_id, ``episodes`` (one summary each:
        success, transient_success, mean_momentary_success, return, late_steps, ...) and
        ``aggregate``."""
        document: dict[str, Any] = json.loads(self.read_artifact(job_id, "results.json"))
        return document

    def download(
        self,
        job_id: int,
        name: str,
        dest: Path | str,
        on_progress: Callable[[int, int], None] | None = None,
        attempt: int | None = None,
        max_resumes: int = 5,
    ) -> DownloadResult:
        """Download one artifact to ``dest``: a file path, or a folder to put ``name`` in
        (an existing folder, or a path ending in ``/``).

        The bytes go to ``<dest>.part`` first; an interrupted download (a dropped
        connection now, or a killed process earlier) continues from that file's size with
        an HTTP Range request. The whole file's sha256 is checked against the server's
        before the file gets its name. ``on_progress(done, total)`` after each chunk.
        A file already at ``dest`` with the right checksum is not fetched again.
        """
        target = Path(dest)
        if target.is_dir() or str(dest).endswith(("/", os.sep)):
            target = target / name
        target.parent.mkdir(parents=True, exist_ok=True)
        listed = {a.name: a for a in self.list_artifacts(job_id, attempt)}
        if name not in listed:
            raise ApiError(404, f"job {job_id} has no artifact {name!r}", "GET", "")
        artifact = listed[name]
        if (
            target.exists()
            and target.stat().st_size == artifact.size
            and file_sha256(target) == artifact.sha256
        ):
            if on_progress is not None:
                on_progress(artifact.size, artifact.size)
            return DownloadResult(target, artifact.size, artifact.sha256, 0, skipped=True)
        part = target.with_name(target.name + ".part")
        resumed_from = part.stat().st_size if part.exists() else 0
        if resumed_from > artifact.size:
            part.unlink()
            resumed_from = 0
        expected = artifact.sha256
        part.touch()  # an empty artifact is a file too
        tries = 0
        while True:
            have = part.stat().st_size if part.exists() else 0
            if have == artifact.size:
                break
            headers = {"Range": f"bytes={have}-"} if have else {}
            try:
                with self.http.stream(
                    "GET",
                    f"/jobs/{job_id}/artifacts/{name}",
                    params={"attempt": artifact.attempt},
                    headers=headers,
                    timeout=httpx.Timeout(30.0, connect=5.0, read=120.0),
                ) as response:
                    expected = response.headers.get("x-checksum-sha256", expected)
                    mode = "ab" if response.status_code == 206 else "wb"
                    done = have if mode == "ab" else 0
                    with part.open(mode) as handle:
                        for chunk in response.iter_bytes(_CHUNK):
                            handle.write(chunk)
                            done += len(chunk)
                            if on_progress is not None:
                                on_progress(done, artifact.size)
                break
            except (httpx.TransportError, ServerUnreachable) as error:
                tries += 1
                if tries > max_resumes:
                    raise
                log.info("event=download_resume job=%s name=%s cause=%r", job_id, name, error)
                time.sleep(min(0.5 * tries, 5.0))
            except ApiError as error:
                if error.status_code != 416:
                    raise
                part.unlink(missing_ok=True)  # the partial file does not fit: start over
                tries += 1
                if tries > max_resumes:
                    raise
        actual = file_sha256(part)
        if actual != expected:
            part.unlink(missing_ok=True)
            raise ChecksumMismatch(name, expected, actual)
        os.replace(part, target)
        return DownloadResult(target, artifact.size, actual, resumed_from)

    # -- evaluations --------------------------------------------------------------------
    def submit_evaluation(
        self,
        repository: str,
        ref: str,
        task: TaskName,
        *,
        n_robots: int = 6,
        episode_length: int | None = None,
        clock: ClockMode = ClockMode.REALTIME,
    ) -> Evaluation:
        """One submission on ``n_robots`` robots with each robot's fixed goals (sent once)."""
        body: dict[str, Any] = {
            "repository": repository,
            "ref": ref,
            "task": task,
            "n_robots": n_robots,
            "clock": clock,
        }
        if episode_length is not None:
            body["episode_length"] = episode_length
        response = self.http.request("POST", "/evaluations", json=body)
        return Evaluation.model_validate(response.json())

    def get_evaluation(self, evaluation_id: int) -> Evaluation:
        response = self.http.request("GET", f"/evaluations/{evaluation_id}")
        return Evaluation.model_validate(response.json())

    def wait_evaluation(
        self,
        evaluation_id: int,
        on_event: Callable[[int, JobEvent], None] | None = None,
        timeout: float | None = None,
    ) -> Evaluation:
        """Wait for each of the evaluation's jobs in turn (by their event streams)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for job in self.get_evaluation(evaluation_id).jobs:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            callback = None if on_event is None else _bind(on_event, job.id)
            try:
                self.wait(job.id, callback, timeout=remaining)
            except WaitTimeout:
                raise WaitTimeout(job.id, timeout or 0.0) from None
        return self.get_evaluation(evaluation_id)

    # -- benchmark campaigns and leaderboards ---------------------------------------------
    def create_campaign(
        self,
        name: str,
        task: TaskName,
        dataset: str,
        algorithm: str,
        seeds: list[tuple[str, str]],
        *,
        robots: list[str] | None = None,
        robot_set: str | None = None,
        n_episodes: int | None = None,
        episode_length: int | None = None,
        clock: ClockMode = ClockMode.REALTIME,
    ) -> Campaign:
        """Evaluate each seed's policy, given as (repository, ref), on the same robots:
        ``robots``, an operator's named ``robot_set``, or every robot in service (sent
        once)."""
        body: dict[str, Any] = {
            "name": name,
            "task": task,
            "dataset": dataset,
            "algorithm": algorithm,
            "seeds": [SeedSubmission(repository=r, ref=ref).model_dump() for r, ref in seeds],
            "clock": clock,
        }
        if robots is not None:
            body["robots"] = robots
        if robot_set is not None:
            body["robot_set"] = robot_set
        if n_episodes is not None:
            body["n_episodes"] = n_episodes
        if episode_length is not None:
            body["episode_length"] = episode_length
        response = self.http.request("POST", "/campaigns", json=body)
        return Campaign.model_validate(response.json())

    def list_campaigns(self) -> list[CampaignSummary]:
        document = self.http.request("GET", "/campaigns").json()
        return [CampaignSummary.model_validate(c) for c in document]

    def get_campaign(self, name: str) -> Campaign:
        response = self.http.request("GET", f"/campaigns/{quote(name, safe='')}")
        return Campaign.model_validate(response.json())

    def cancel_campaign(self, name: str) -> Campaign:
        response = self.http.request("POST", f"/campaigns/{quote(name, safe='')}/cancel")
        return Campaign.model_validate(response.json())

    def resume_campaign(self, name: str) -> Campaign:
        response = self.http.request("POST", f"/campaigns/{quote(name, safe='')}/resume")
        return Campaign.model_validate(response.json())

    def list_leaderboards(self) -> list[LeaderboardIndexEntry]:
        document = self.http.request("GET", "/leaderboards").json()
        return [LeaderboardIndexEntry.model_validate(b) for b in document]

    @staticmethod
    def _board_query(
        robot_set: str | None,
        metric: LeaderboardMetric | str,
        comparison: Comparison | str | None,
        fmt: str | None = None,
    ) -> dict[str, str]:
        params = {"metric": str(metric)}
        if robot_set is not None:
            params["robot_set"] = robot_set
        if comparison is not None:
            params["comparison"] = str(comparison)
        if fmt is not None:
            params["format"] = fmt
        return params

    def leaderboard(
        self,
        task: TaskName,
        dataset: str,
        *,
        robot_set: str | None = None,
        metric: LeaderboardMetric | str = LeaderboardMetric.SUCCESS,
        comparison: Comparison | str | None = None,
    ) -> LeaderboardPublic:
        """The algorithms on one dataset; ``comparison`` None is the paper's for the task."""
        response = self.http.request(
            "GET",
            f"/leaderboards/{task}/{quote(dataset, safe='')}",
            params=self._board_query(robot_set, metric, comparison),
        )
        return LeaderboardPublic.model_validate(response.json())

    def task_table(
        self,
        task: TaskName,
        *,
        robot_set: str | None = None,
        metric: LeaderboardMetric | str = LeaderboardMetric.SUCCESS,
        comparison: Comparison | str | None = None,
    ) -> TaskTablePublic:
        """The paper's table of a task: a row per dataset, a column per algorithm."""
        response = self.http.request(
            "GET",
            f"/leaderboards/{task}",
            params=self._board_query(robot_set, metric, comparison),
        )
        return TaskTablePublic.model_validate(response.json())

    def leaderboard_export(
        self,
        task: TaskName,
        dataset: str | None,
        fmt: str,
        *,
        robot_set: str | None = None,
        metric: LeaderboardMetric | str = LeaderboardMetric.SUCCESS,
        comparison: Comparison | str | None = None,
    ) -> str:
        """A board (``dataset``) or the task table (None) as csv, markdown or latex."""
        path = f"/leaderboards/{task}"
        if dataset is not None:
            path += f"/{quote(dataset, safe='')}"
        response = self.http.request(
            "GET", path, params=self._board_query(robot_set, metric, comparison, fmt)
        )
        return response.text

    # -- the cluster --------------------------------------------------------------------
    def list_robots(self) -> list[Robot]:
        document = self.http.request("GET", "/robots").json()
        robots: list[Robot] = RobotsPublic.model_validate(document).data
        return robots


def _bind(callback: Callable[[int, JobEvent], None], job_id: int) -> Callable[[JobEvent], None]:
    return lambda event: callback(job_id, event)
