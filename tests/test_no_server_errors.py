"""No input gets a 5xx: what broke the API before is now a 4xx that says what to fix.

Each test is a reproduction from issue 10 (part 2) or from the schemathesis run of
``test_api_fuzz.py``, on SQLite and on PostgreSQL. The test client raises a server error
as an exception, so any 500 fails a test loudly.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from server_fixtures import API, REPOSITORY, Cluster, UserHandle, Worker

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Job, Role

MAX_ID = 2**31 - 1
#: Above 2^64: SQLite's OverflowError before.
HUGE = "99999999999999999999"
#: Fits SQLite's 64-bit integers, not PostgreSQL's INTEGER ("integer out of range").
OVER_INT32 = str(MAX_ID + 1)


def _detail(response: Any) -> list[dict[str, Any]]:
    detail = response.json()["detail"]
    assert isinstance(detail, list) and detail, detail
    return detail


def _people(cluster: Cluster) -> tuple[UserHandle, UserHandle, Worker, int]:
    """A researcher, an admin, a robot, and the researcher's job, run to success."""
    researcher = cluster.user("rita")
    admin = cluster.user("ada", Role.ADMIN)
    robot = cluster.robot("sim-0")
    job_id = cluster.submit_ok(researcher)
    cluster.dispatch()
    robot.run_to(job_id)
    return researcher, admin, robot, job_id


def _id_requests(job_id: int, bad: str) -> list[tuple[str, str, str, dict[str, Any]]]:
    """Every route that takes an id, an offset or an attempt, with ``bad`` in its place:
    (caller, method, path, request arguments)."""
    progress = {"episode": 1, "step": 0, "episode_length": 10}
    self_test = {"passed": True, "summary": "ok", "checks": []}
    return [
        ("researcher", "GET", f"/jobs/{bad}", {}),
        ("researcher", "GET", f"/jobs?offset={bad}", {}),
        ("researcher", "POST", f"/jobs/{bad}/cancel", {}),
        ("researcher", "GET", f"/jobs/{bad}/events", {}),
        ("researcher", "GET", f"/jobs/{job_id}/events?after={bad}", {}),
        ("researcher", "GET", f"/jobs/{bad}/artifacts", {}),
        ("researcher", "GET", f"/jobs/{job_id}/artifacts?attempt={bad}", {}),
        ("researcher", "GET", f"/jobs/{bad}/artifacts/report.json", {}),
        ("researcher", "GET", f"/jobs/{job_id}/artifacts/report.json?attempt={bad}", {}),
        ("researcher", "GET", f"/evaluations/{bad}", {}),
        ("researcher", "GET", f"/dashboard/events?limit={bad}", {}),
        ("admin", "POST", f"/alerts/{bad}/ack", {}),
        ("robot", "POST", f"/internal/robots/commands/{bad}/ack", {"json": {}}),
        ("robot", "POST", f"/internal/jobs/{bad}/claim", {}),
        ("robot", "POST", f"/internal/jobs/{bad}/state", {"json": {"state": "running"}}),
        ("robot", "POST", f"/internal/jobs/{bad}/progress", {"json": progress}),
        ("robot", "POST", f"/internal/jobs/{bad}/logs", {"json": {"lines": ["x"]}}),
        ("robot", "POST", f"/internal/robots/self-test?job_id={bad}", {"json": self_test}),
        ("robot", "POST", f"/internal/robots/self-test?command_id={bad}", {"json": self_test}),
        ("robot", "PUT", f"/internal/jobs/{bad}/artifacts/a.txt?attempt=1", {"content": b"x"}),
        ("robot", "PUT", f"/internal/jobs/{job_id}/artifacts/a.txt?attempt={bad}", {}),
    ]


@pytest.mark.parametrize("bad", [HUGE, OVER_INT32, "-1"])
def test_ids_outside_the_database_range_are_422_naming_the_parameter(
    cluster: Cluster, bad: str
) -> None:
    researcher, admin, robot, job_id = _people(cluster)
    headers = {"researcher": researcher.headers, "admin": admin.headers, "robot": robot.headers}
    for caller, method, path, kwargs in _id_requests(job_id, bad):
        response = cluster.client.request(method, f"{API}{path}", headers=headers[caller], **kwargs)
        where = (caller, method, path)
        assert response.status_code == 422, (where, response.text)
        (error,) = _detail(response)
        assert error["loc"][0] in ("path", "query"), (where, error)
        assert error["input"] == bad, (where, error)
        limit = "2147483647" if bad != "-1" else "greater than or equal to"
        assert limit in error["msg"], (where, error)


def test_the_largest_id_is_an_ordinary_not_found(cluster: Cluster) -> None:
    researcher, admin, robot, _ = _people(cluster)
    assert cluster.client.get(f"{API}/jobs/{MAX_ID}", headers=researcher.headers).status_code == 404
    assert (
        cluster.client.post(f"{API}/alerts/{MAX_ID}/ack", headers=admin.headers).status_code == 404
    )
    assert robot.claim(MAX_ID).status_code == 409
    listed = cluster.client.get(f"{API}/jobs?offset={MAX_ID}", headers=researcher.headers)
    assert listed.status_code == 200 and listed.json()["data"] == []


def _stream_ids(text: str) -> list[int]:
    return [int(line[4:]) for line in text.splitlines() if line.startswith("id: ")]


def test_last_event_id_must_be_an_event_id(cluster: Cluster) -> None:
    researcher, _, _, job_id = _people(cluster)
    url = f"{API}/jobs/{job_id}/events"
    for bad in ("abc", HUGE, "-1", "1.5"):
        response = cluster.client.get(url, headers={**researcher.headers, "Last-Event-ID": bad})
        assert response.status_code == 422, (bad, response.text)
        (error,) = _detail(response)
        assert error["loc"] == ["header", "last-event-id"], error

    everything = cluster.client.get(url, headers=researcher.headers)
    assert everything.status_code == 200
    ids = _stream_ids(everything.text)
    assert len(ids) >= 3
    # a reconnecting EventSource gets only what came after the last event it saw
    resumed = cluster.client.get(url, headers={**researcher.headers, "Last-Event-ID": str(ids[1])})
    assert resumed.status_code == 200
    assert _stream_ids(resumed.text) == ids[2:]
    assert "event: end" in resumed.text


_BODY = '{"repository": "' + REPOSITORY + '", "ref": "main", "task": "push"%s}'


@pytest.mark.parametrize(
    ("body", "hint"),
    [
        (_BODY % ', "n_episodes": 1e999', "too large: send a finite number"),
        (_BODY % ', "n_episodes": NaN', "NaN is not a JSON number"),
        (_BODY % ', "n_episodes": Infinity', "Infinity is not a JSON number"),
        (_BODY % ', "n_episodes": -Infinity', "-Infinity is not a JSON number"),
        ('{"repository": "\\ud800", "ref": "main", "task": "push"}', "lone UTF-16 surrogate"),
        (_BODY % ', "\\udc00": 1', "lone UTF-16 surrogate"),
        (_BODY % ', "n_episodes": %s' % ("9" * 5000), "send a smaller number"),
    ],
)
def test_what_json_cannot_hold_is_422_saying_what_to_send(
    cluster: Cluster, body: str, hint: str
) -> None:
    researcher = cluster.user("rita")
    response = cluster.client.post(
        f"{API}/jobs",
        content=body.encode(),
        headers={**researcher.headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422, response.text
    (error,) = _detail(response)
    assert error["type"] == "json_invalid"
    assert hint in error["msg"], error
    assert cluster.client.get(f"{API}/jobs", headers=researcher.headers).json()["count"] == 0


def test_a_body_that_is_not_utf8_is_422(cluster: Cluster) -> None:
    researcher = cluster.user("rita")
    for content_type in ("application/json", "text/plain"):
        response = cluster.client.post(
            f"{API}/jobs",
            content=b'{"repository": "\xed\xa0\x80\xff"}',
            headers={**researcher.headers, "Content-Type": content_type},
        )
        assert response.status_code == 422, (content_type, response.text)
        json.dumps(response.json())  # the echoed input is plain JSON text


def test_a_valid_surrogate_pair_is_accepted(cluster: Cluster) -> None:
    """Only lone surrogates are refused: an escaped emoji is one character."""
    researcher = cluster.user("rita")
    response = cluster.client.post(
        f"{API}/jobs",
        content=(_BODY % ', "robot": "\\ud83e\\udd16"').encode(),
        headers={**researcher.headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422, response.text  # no such robot, said as such
    assert "\N{ROBOT FACE}" in response.json()["detail"]


def test_worker_reports_beyond_what_the_database_holds_are_422(cluster: Cluster) -> None:
    """Before, these were answered 204 and lost at the commit (after the response)."""
    researcher = cluster.user("rita")
    robot = cluster.robot("sim-0")
    job_id = cluster.submit_ok(researcher)
    cluster.dispatch()
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, JobStatus.RUNNING).status_code == 204
    url = f"{API}/internal/jobs/{job_id}/progress"
    good = {"episode": 1, "step": 3, "episode_length": 10}
    for field, value in [
        ("episode", 2**31),
        ("step", 2**64),
        ("episode_length", -1),
        ("episode_return", "NaN"),
        ("episode_return", "inf"),
    ]:
        response = cluster.client.post(url, json={**good, field: value}, headers=robot.headers)
        assert response.status_code == 422, (field, value, response.text)
        assert _detail(response)[0]["loc"] == ["body", field]
    assert robot.progress(job_id, 1, 3, 10).status_code == 204
    assert cluster.get_job(researcher, job_id)["progress"]["step"] == 3

    too_long = cluster.client.post(
        f"{API}/internal/robots/register", json={"backend": "b" * 17}, headers=robot.headers
    )
    assert too_long.status_code == 422, too_long.text
    assert _detail(too_long)[0]["loc"] == ["body", "backend"]


def test_nul_is_refused_in_paths_queries_and_stored_fields(cluster: Cluster) -> None:
    """PostgreSQL refuses NUL in text: a 500 there before; now 422 on both databases."""
    researcher, admin, robot, _ = _people(cluster)
    for headers, method, path, kwargs, loc in [
        (admin.headers, "GET", "/jobs?user=a%00b", {}, ["query", "user"]),
        (admin.headers, "POST", "/robots/sim%000/drain", {}, ["path", "name"]),
        (admin.headers, "POST", "/robots/sim-0/drain", {"json": {"reason": "a\0"}}, None),
        (
            researcher.headers,
            "POST",
            "/jobs",
            {"json": {"repository": REPOSITORY, "ref": "main", "task": "push", "robot": "sim\0"}},
            ["body", "robot"],
        ),
        (
            robot.headers,
            "POST",
            "/internal/robots/register",
            {"json": {"backend": "s\0"}},
            ["body", "backend"],
        ),
    ]:
        response = cluster.client.request(method, f"{API}{path}", headers=headers, **kwargs)
        assert response.status_code == 422, (path, response.text)
        error = _detail(response)[0]
        assert "NUL" in error["msg"], error
        assert loc is None or error["loc"] == loc, error


def test_a_nul_in_a_workers_message_does_not_lose_the_report(cluster: Cluster) -> None:
    researcher = cluster.user("rita")
    robot = cluster.robot("sim-0")
    job_id = cluster.submit_ok(researcher)
    cluster.dispatch()
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, JobStatus.RUNNING).status_code == 204
    failed = robot.report(job_id, JobStatus.FAILED, message="policy raised: a\0b")
    assert failed.status_code == 204, failed.text
    job = cluster.job_row(job_id)
    assert isinstance(job, Job) and job.state is JobStatus.FAILED
    assert cluster.get_job(researcher, job_id)["error"] == "policy raised: a\\x00b"
