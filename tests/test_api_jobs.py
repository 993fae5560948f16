"""The public job API, on SQLite and PostgreSQL: submit, read, list, cancel, visibility,
auth, quotas, repository policy, validation, body limits and artifacts."""

from __future__ import annotations

import hashlib
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
import server_fixtures as sf
from server_fixtures import API, REPOSITORY, Cluster

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Role


def _when(value: str) -> datetime:
    return datetime.fromisoformat(value)


# -- submit, read, list ----------------------------------------------------------------


def test_submit_returns_id_and_queue_position(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    first = cluster.submit(alice)
    second = cluster.submit(alice, task="lift", n_episodes=2)
    assert first.status_code == 202, first.text
    assert second.status_code == 202, second.text
    assert first.json()["state"] == "queued"
    assert first.json()["queue_position"] == 1
    assert second.json()["queue_position"] == 2
    assert second.json()["id"] > first.json()["id"]

    job = cluster.get_job(alice, second.json()["id"])
    assert job["state"] == "queued"
    assert job["user"] == "alice"
    assert job["task"] == "lift"
    assert job["repository"] == REPOSITORY
    assert job["n_episodes"] == 2
    assert job["attempt"] == 1
    assert job["queue_position"] == 2
    assert job["progress"] == {"episode": 0, "n_episodes": 2, "step": 0, "episode_length": 0}
    assert job["created_at"] is not None
    assert job["started_at"] is None and job["finished_at"] is None


def test_job_progress_and_timestamps_follow_the_worker(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    assert cluster.dispatch()[0].job_id == job_id
    assert cluster.get_job(alice, job_id)["queue_position"] == 0  # waiting for its robot

    assert worker.claim(job_id).status_code == 200
    job = cluster.get_job(alice, job_id)
    assert job["state"] == "preparing"
    assert job["robot"] == "r1"
    assert job["queue_position"] is None
    assert _when(job["started_at"]) >= _when(job["created_at"])

    assert worker.report(job_id, "running", commit="a" * 40).status_code == 204
    assert worker.progress(job_id, episode=3, step=120, episode_length=750).status_code == 204
    assert worker.logs(job_id, ["episode 3 started"]).status_code == 204
    job = cluster.get_job(alice, job_id)
    assert job["state"] == "running"
    assert job["commit"] == "a" * 40
    assert job["progress"] == {"episode": 3, "n_episodes": 8, "step": 120, "episode_length": 750}

    worker.finish(job_id)
    job = cluster.get_job(alice, job_id)
    assert job["state"] == "succeeded"
    assert _when(job["finished_at"]) >= _when(job["started_at"])

    # the live stream of a finished job: every event, then "end"
    events = cluster.client.get(f"{API}/jobs/{job_id}/events", headers=alice.headers)
    assert events.status_code == 200
    text = events.text
    assert "event: state" in text and "event: progress" in text and "episode 3 started" in text
    assert text.rstrip().endswith('data: {"state": "succeeded"}')


def test_list_jobs_paginates_and_filters(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    operator = cluster.user("olga", Role.OPERATOR)
    alice_jobs = [cluster.submit_ok(alice) for _ in range(3)]
    bob_job = cluster.submit_ok(bob)
    assert cluster.cancel(alice, alice_jobs[0]).status_code == 200

    page = cluster.client.get(f"{API}/jobs", params={"limit": 2}, headers=alice.headers).json()
    assert page["count"] == 3
    assert [j["id"] for j in page["data"]] == [alice_jobs[2], alice_jobs[1]]  # newest first
    page = cluster.client.get(
        f"{API}/jobs", params={"limit": 2, "offset": 2}, headers=alice.headers
    ).json()
    assert page["count"] == 3
    assert [j["id"] for j in page["data"]] == [alice_jobs[0]]

    cancelled = cluster.client.get(
        f"{API}/jobs", params={"state": "cancelled"}, headers=alice.headers
    ).json()
    assert [j["id"] for j in cancelled["data"]] == [alice_jobs[0]]
    assert cancelled["count"] == 1

    # a researcher's user filter cannot widen the view
    as_bob = cluster.client.get(f"{API}/jobs", params={"user": "alice"}, headers=bob.headers)
    assert [j["id"] for j in as_bob.json()["data"]] == [bob_job]

    everyone = cluster.client.get(f"{API}/jobs", headers=operator.headers).json()
    assert everyone["count"] == 4
    only_bob = cluster.client.get(
        f"{API}/jobs", params={"user": "bob"}, headers=operator.headers
    ).json()
    assert [j["id"] for j in only_bob["data"]] == [bob_job]
    queued_alice = cluster.client.get(
        f"{API}/jobs", params={"user": "alice", "state": "queued"}, headers=operator.headers
    ).json()
    assert sorted(j["id"] for j in queued_alice["data"]) == alice_jobs[1:]

    for bad in ({"limit": 0}, {"limit": 501}, {"offset": -1}, {"state": "exploded"}):
        response = cluster.client.get(f"{API}/jobs", params=bad, headers=alice.headers)
        assert response.status_code == 422, bad


# -- visibility and auth ---------------------------------------------------------------


def test_researcher_sees_only_own_jobs_and_artifacts(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    operator = cluster.user("olga", Role.OPERATOR)
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    assert worker.claim(job_id).status_code == 200
    assert worker.upload(job_id, "results.json", b'{"ok": true}').status_code == 200
    worker.finish(job_id)

    for method, path in [
        ("GET", f"/jobs/{job_id}"),
        ("POST", f"/jobs/{job_id}/cancel"),
        ("GET", f"/jobs/{job_id}/events"),
        ("GET", f"/jobs/{job_id}/artifacts"),
        ("GET", f"/jobs/{job_id}/artifacts/results.json"),
    ]:
        response = cluster.client.request(method, f"{API}{path}", headers=bob.headers)
        assert response.status_code == 404, (method, path, response.text)
        assert "not found" in response.json()["detail"]
    # a job that does not exist looks the same
    assert cluster.client.get(f"{API}/jobs/999999", headers=bob.headers).status_code == 404
    assert cluster.client.get(f"{API}/jobs", headers=bob.headers).json()["count"] == 0

    assert cluster.get_job(operator, job_id)["user"] == "alice"
    listed = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=operator.headers)
    assert [a["name"] for a in listed.json()["data"]] == ["results.json"]
    download = cluster.client.get(
        f"{API}/jobs/{job_id}/artifacts/results.json", headers=operator.headers
    )
    assert download.content == b'{"ok": true}'


@pytest.mark.parametrize(
    "headers, says",
    [
        ({}, "missing token"),
        ({"Authorization": "Bearer tfc_not-a-real-token"}, "token not valid"),
        ({"Authorization": "Basic YWxpY2U6c2VjcmV0"}, "missing token"),
    ],
)
def test_missing_or_invalid_token_is_401_with_login_hint(
    cluster: Cluster, headers: dict[str, str], says: str
) -> None:
    for method, path in [("GET", "/jobs"), ("POST", "/jobs"), ("GET", "/jobs/1")]:
        response = cluster.client.request(
            method,
            f"{API}{path}",
            headers=headers,
            json={"repository": REPOSITORY, "ref": "main", "task": "push"},
        )
        assert response.status_code == 401, (method, path)
        detail = response.json()["detail"]
        assert says in detail
        assert "Authorization: Bearer" in detail and "trifinger-submit login" in detail
        assert response.headers["www-authenticate"] == "Bearer"


def test_robot_and_user_tokens_do_not_cross(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    assert cluster.client.get(f"{API}/jobs", headers=worker.headers).status_code == 401
    heartbeat = cluster.client.post(f"{API}/internal/robots/heartbeat", headers=alice.headers)
    assert heartbeat.status_code == 401


def test_over_quota_is_429_with_the_limit(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    jobs = [cluster.submit_ok(alice) for _ in range(3)]
    response = cluster.submit(alice)
    assert response.status_code == 429
    assert "the limit is 3" in response.json()["detail"]
    assert cluster.submit(bob).status_code == 202  # quotas are per user
    # a cancelled job frees a place
    assert cluster.cancel(alice, jobs[0]).status_code == 200
    assert cluster.submit(alice).status_code == 202


# -- what a submission may contain -----------------------------------------------------


@pytest.mark.parametrize(
    "repository, says",
    [
        ("https://gitlab.com/someone/policy", "gitlab.com"),
        ("http://github.com/someone/policy", "http"),
        ("ext::git-remote-evil%20--pwn", "ext"),
        ("file:///etc/passwd", "file"),
        ("/srv/policies/mine", ""),
        ("https://user:hunter2@github.com/someone/policy", "credential"),
        ("https://ghp_abcdef@github.com/someone/policy", "credential"),
    ],
)
def test_repository_policy_at_submit(cluster: Cluster, repository: str, says: str) -> None:
    alice = cluster.user("alice")
    response = cluster.submit(alice, repository=repository)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, str) and detail
    assert says.lower() in detail.lower()
    assert "hunter2" not in detail and "ghp_abcdef" not in detail  # never echo a secret
    assert cluster.client.get(f"{API}/jobs", headers=alice.headers).json()["count"] == 0


@pytest.mark.parametrize(
    "body, field",
    [
        ({"ref": "main", "task": "push"}, "repository"),
        ({"repository": REPOSITORY, "task": "push"}, "ref"),
        ({"repository": REPOSITORY, "ref": "main", "task": "juggle"}, "task"),
        (
            {"repository": REPOSITORY, "ref": "main", "task": "push", "n_episodes": "many"},
            "n_episodes",
        ),
        ({"repository": REPOSITORY, "ref": "main", "task": "push", "n_episodes": 0}, "n_episodes"),
        ({"repository": 42, "ref": "main", "task": "push"}, "repository"),
        ({"repository": REPOSITORY, "ref": "main", "task": "push", "priority": 9}, "priority"),
        ({"repository": REPOSITORY, "ref": "main", "task": "push", "clock": "warp"}, "clock"),
    ],
)
def test_malformed_body_is_422_with_field_errors(
    cluster: Cluster, body: dict[str, object], field: str
) -> None:
    alice = cluster.user("alice")
    response = cluster.client.post(f"{API}/jobs", json=body, headers=alice.headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, list) and detail
    assert any(error["loc"] == ["body", field] for error in detail), detail


def test_not_json_and_bad_refs_are_422(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    response = cluster.client.post(
        f"{API}/jobs",
        content=b"{not json",
        headers={**alice.headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422
    assert isinstance(response.json()["detail"], list)
    for ref in ("--upload-pack=touch /tmp/x", "-x"):
        response = cluster.submit(alice, ref=ref)
        assert response.status_code == 422, ref
    response = cluster.submit(alice, robot="no-such-robot")
    assert response.status_code == 422
    assert "GET /api/v1/robots" in response.json()["detail"]


def test_request_body_over_the_limit_is_413(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    limit = cluster.settings.max_request_bytes
    huge = b'{"repository": "' + b"x" * (limit + 10) + b'", "ref": "main", "task": "push"}'
    headers = {**alice.headers, "Content-Type": "application/json"}
    response = cluster.client.post(f"{API}/jobs", content=huge, headers=headers)
    assert response.status_code == 413
    assert str(limit) in response.json()["detail"]

    # without Content-Length (chunked transfer): counted as it arrives
    def chunks():  # type: ignore[no-untyped-def]
        for start in range(0, len(huge), 8192):
            yield huge[start : start + 8192]

    response = cluster.client.post(f"{API}/jobs", content=chunks(), headers=headers)
    assert response.status_code == 413, response.text
    assert str(limit) in response.json()["detail"]
    assert cluster.client.get(f"{API}/jobs", headers=alice.headers).json()["count"] == 0

    # a lying Content-Length does not help either
    small = cluster.client.post(
        f"{API}/jobs", content=huge, headers={**headers, "Content-Length": "10"}
    )
    assert small.status_code in (400, 413, 422)


# -- artifacts -------------------------------------------------------------------------


def _running_job(cluster: Cluster, **submitted: Any) -> tuple[sf.UserHandle, sf.Worker, int]:
    """A job its robot runs: the robot uploads its files before it reports the end."""
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, **submitted)
    cluster.dispatch()
    assert worker.claim(job_id).status_code == 200
    assert worker.report(job_id, JobStatus.RUNNING).status_code == 204
    return alice, worker, job_id


def test_artifact_upload_list_download_and_range(cluster: Cluster) -> None:
    alice, worker, job_id = _running_job(cluster)
    content = bytes(range(256)) * 40
    stored = worker.upload(job_id, "episode-0.h5", content)
    assert stored.status_code == 200, stored.text
    digest = hashlib.sha256(content).hexdigest()
    assert stored.json() == {"name": "episode-0.h5", "size": len(content), "sha256": digest}
    assert worker.upload(job_id, "stdout.txt", b"hello\n", checksum=None).status_code == 200

    listed = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers).json()
    assert listed["count"] == 2
    assert [(a["name"], a["size"], a["attempt"]) for a in listed["data"]] == [
        ("episode-0.h5", len(content), 1),
        ("stdout.txt", 6, 1),
    ]
    url = listed["data"][0]["url"]
    download = cluster.client.get(url, headers=alice.headers)
    assert download.status_code == 200
    assert download.content == content
    assert download.headers["x-checksum-sha256"] == digest

    part = cluster.client.get(url, headers={**alice.headers, "Range": "bytes=0-9"})
    assert part.status_code == 206
    assert part.content == content[:10]
    assert part.headers["content-range"] == f"bytes 0-9/{len(content)}"

    missing = cluster.client.get(f"{API}/jobs/{job_id}/artifacts/nope.txt", headers=alice.headers)
    assert missing.status_code == 404


def test_artifact_checksum_mismatch_is_422_and_keeps_the_stored_file(cluster: Cluster) -> None:
    alice, worker, job_id = _running_job(cluster)
    assert worker.upload(job_id, "results.json", b"good").status_code == 200
    bad = worker.upload(job_id, "results.json", b"tampered", checksum="0" * 64)
    assert bad.status_code == 409  # declared other bytes than the stored: never replaced
    bad = worker.upload(
        job_id, "results.json", b"tampered", checksum=hashlib.sha256(b"good").hexdigest()
    )
    assert bad.status_code == 422
    assert "checksum mismatch" in bad.json()["detail"]
    download = cluster.client.get(
        f"{API}/jobs/{job_id}/artifacts/results.json", headers=alice.headers
    )
    assert download.content == b"good"
    assert download.headers["x-checksum-sha256"] == hashlib.sha256(b"good").hexdigest()
    first = worker.upload(job_id, "other.json", b"x", checksum="f" * 64)
    assert first.status_code == 422
    listed = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers).json()
    assert [a["name"] for a in listed["data"]] == ["results.json"]


def test_a_stored_artifact_is_never_replaced_and_an_ended_job_takes_only_its_videos(
    cluster: Cluster,
) -> None:
    """A stolen robot token cannot rewrite what a job's owner was shown: a stored file
    takes only its own bytes again (a retry), and once the job has ended only the videos
    it waits for are taken."""
    alice, worker, job_id = _running_job(cluster, n_episodes=1)
    results = b'{"aggregate": {"n_completed": 1}}'
    assert worker.upload(job_id, "results.json", results).status_code == 200
    forged = b'{"aggregate": {"n_completed": 100}}'
    for checksum in ("auto", None):  # refused on the declared sum, and on the bytes' own
        replaced = worker.upload(job_id, "results.json", forged, checksum=checksum)
        assert replaced.status_code == 409, replaced.text
        assert "never replaced" in replaced.json()["detail"]
    assert worker.upload(job_id, "results.json", results).status_code == 200  # a retry
    worker.finish(job_id)

    assert worker.upload(job_id, "results.json", results).status_code == 200  # a late retry
    for name, content in (("results.json", forged), ("report.json", b"{}")):
        after = worker.upload(job_id, name, content)
        assert after.status_code == 409, after.text
    assert "only the videos the job waits for, not report.json" in after.json()["detail"]
    assert cluster.job_row(job_id).video_state == "pending"
    assert worker.upload(job_id, "episode-000.mp4", b"\x00\x00\x00\x18ftypmp42").is_success
    download = cluster.client.get(
        f"{API}/jobs/{job_id}/artifacts/results.json", headers=alice.headers
    )
    assert download.content == results
    assert download.headers["x-checksum-sha256"] == hashlib.sha256(results).hexdigest()
    listed = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers).json()
    assert [a["name"] for a in listed["data"]] == ["episode-000.mp4", "results.json"]


def test_an_ended_job_without_videos_takes_no_upload(cluster: Cluster) -> None:
    _alice, worker, job_id = _running_job(cluster, n_episodes=1, video=False)
    worker.finish(job_id)
    refused = worker.upload(job_id, "episode-000.mp4", b"\x00\x00\x00\x18ftypmp42")
    assert refused.status_code == 409, refused.text


def test_robot_cannot_upload_for_a_job_not_assigned_to_it(cluster: Cluster) -> None:
    alice, _worker, job_id = _running_job(cluster)
    other = cluster.robot("r2")
    response = other.upload(job_id, "results.json", b"forged")
    assert response.status_code == 404
    assert (
        cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers).json()["count"]
        == 0
    )
    assert not list(cluster.settings.artifact_dir.rglob("results.json"))


@pytest.mark.parametrize(
    "name",
    [
        "../secret.txt",
        "..%2fsecret.txt",
        "%2e%2e%2fsecret.txt",
        "%2e%2e%2f%2e%2e%2fsecret.txt",
        "..%5csecret.txt",
        "sub%2fsecret.txt",
        "a/b",
        ".hidden",
        "..",
        "%2e%2e",
        "name%00.txt",
    ],
)
def test_artifact_names_never_escape_the_store(cluster: Cluster, name: str) -> None:
    alice, worker, job_id = _running_job(cluster)
    store = cluster.settings.artifact_dir
    secret = store.parent / "secret.txt"
    store.mkdir(parents=True, exist_ok=True)
    secret.write_bytes(b"TOP SECRET")
    (store / str(job_id)).mkdir(parents=True, exist_ok=True)
    (store / str(job_id) / "secret.txt").write_bytes(b"NOT RECORDED")
    before = _files(store.parent)

    upload = worker.client.put(
        f"{API}/internal/jobs/{job_id}/artifacts/{name}",
        params={"attempt": 1},
        content=b"overwritten",
        headers=worker.headers,
    )
    assert upload.status_code in (404, 405, 422), upload.status_code
    assert _files(store.parent) == before
    assert secret.read_bytes() == b"TOP SECRET"

    download = cluster.client.get(f"{API}/jobs/{job_id}/artifacts/{name}", headers=alice.headers)
    if "/artifacts/" in download.url.path:  # ("/artifacts/.." the client resolves itself)
        assert download.status_code in (404, 422), download.status_code
    assert b"SECRET" not in download.content and b"NOT RECORDED" not in download.content


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}
