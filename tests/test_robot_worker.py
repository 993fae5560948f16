"""The robot worker end to end, with real parts only: a real ``redis-server``, the real
server app under uvicorn, the real dispatcher, a real ``trifinger-worker serve`` process
(Celery, solo pool) and real git repositories fetched through ``file://`` URLs, built and
run in the sandbox on the simulated robot with short episodes.

Each test owns its cluster: its Redis, its SQLite database, its artifact folder, its
worker and its work folder, all in the test's ``tmp_path``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from celery import Celery
from hostile_repos import policy_repo
from live_cluster import Cluster, RedisServer, start_cluster, states_of, wait_for
from policies import scripted_push_repo
from served_app import free_port

from trifinger_cluster.client.http import ApiError, HttpClient, RetryPolicy, ServerUnreachable
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.server.dispatcher import RUN_JOB_TASK

ROBOT = "sim-test-1"
QUEUE = f"robot.{ROBOT}"


@pytest.fixture
def redis_url(tmp_path: Path) -> Iterator[str]:
    """A real redis-server on a free port, its files in the test's folder."""
    with RedisServer(tmp_path / "redis") as redis:
        yield redis.url


@pytest.fixture
def cluster(tmp_path: Path, redis_url: str) -> Iterator[Cluster]:
    with start_cluster(tmp_path, redis_url, robots=[ROBOT], users=["alice"]) as found:
        yield found


# -- the tests ----------------------------------------------------------------------------------


def test_job_runs_on_the_worker_and_reports_everything(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", packaging=None)
    job_id = cluster.submit(repo)

    job = cluster.wait_state(job_id, {"succeeded"})
    assert job["commit"] == repo.commit
    assert job["robot"] == ROBOT
    assert job["results"] is not None and "success" in json.dumps(job["results"])
    assert job["progress"]["step"] == 10

    listing = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts").json()
    names = {a["name"] for a in listing["data"]}
    assert {"info.json", "results.json", "episodes.hdf5", "report.json"} <= names, names
    assert {"build_output.txt", "user_stdout.txt", "user_stderr.txt"} <= names, names
    for artifact in listing["data"]:
        assert artifact["attempt"] == 1
        response = cluster.user.get(artifact["url"])
        assert response.status_code == 200, response.text
        assert hashlib.sha256(response.content).hexdigest() == artifact["sha256"]
        assert response.headers["x-checksum-sha256"] == artifact["sha256"]
        assert len(response.content) == artifact["size"]
    report = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content)
    assert report["status"] == "succeeded"
    assert report["self_test"]["passed"] is True

    events = cluster.events(job_id)
    assert states_of(events) == ["queued", "preparing", "running", "self_test", "succeeded"]
    progress = [e["data"] for e in events if e["kind"] == "progress"]
    assert progress, "no progress events"
    summaries = [p["summary"] for p in progress if p.get("summary")]
    assert len(summaries) == 1 and summaries[0]["n_steps"] == 10
    assert progress[-1]["step"] == 10 and progress[-1]["episode"] == 1
    logs = [e["data"]["line"] for e in events if e["kind"] == "log"]
    assert any("episode 1/1 started" in line for line in logs), logs
    assert any(line.startswith("succeeded") for line in logs), logs

    def idle() -> bool:
        robot = cluster.robot()
        return robot["state"] == "idle" and robot["current_job_id"] is None

    wait_for(idle, 10, "the robot to be idle again")
    robot = cluster.robot()
    assert robot["last_self_test"]["passed"] is True
    assert robot["last_self_test"]["job_id"] == job_id
    text = cluster.worker_log_text()
    assert f"event=claimed job={job_id} robot={ROBOT}" in text
    assert f"event=job_done job={job_id} robot={ROBOT} state=succeeded" in text
    # the worker keeps nothing of a job whose reports all arrived
    assert not (cluster.work_dir(ROBOT) / f"job-{job_id}-attempt-1").exists()


def test_a_policy_that_pushes_the_cube_succeeds_and_leaves_the_robot_in_service(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = scripted_push_repo(tmp_path / "scripted-push")
    job_id = cluster.submit(f"file://{repo}", n_episodes=2, episode_length=300)
    job = cluster.wait_state(job_id, {"succeeded"}, timeout=300)
    assert job["robot"] == ROBOT and job["attempt"] == 1
    report = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content)
    assert report["self_test"]["passed"] is True, report["self_test"]["summary"]
    assert report["episodes_completed"] == 2

    def idle() -> bool:
        robot = cluster.robot()
        return robot["state"] == "idle" and robot["current_job_id"] is None

    wait_for(idle, 10, "the robot to be idle again, not drained")


def test_cancel_while_running_stops_safely(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", get_action="time.sleep(0.05)\nreturn np.zeros(9)", packaging=None
    )
    job_id = cluster.submit(repo, episode_length=1500)
    wait_for(
        lambda: cluster.wait_state(job_id, {"running"})["progress"]["step"] > 0,
        120,
        "the first steps",
    )
    response = cluster.user.post(f"/api/v1/jobs/{job_id}/cancel")
    assert response.status_code == 200, response.text
    cancelled_at = time.monotonic()

    job = cluster.wait_state(job_id, {"cancelled"}, timeout=120)
    # heartbeat every 2 s, then zero torque, self-test and uploads
    assert time.monotonic() - cancelled_at < 60
    assert job["progress"]["step"] < 1500

    events = cluster.events(job_id)
    assert states_of(events) == ["queued", "preparing", "running", "self_test", "cancelled"]
    report = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content)
    assert report["status"] == "cancelled"
    assert report["self_test"] is not None and report["self_test"]["passed"] is True
    (summary,) = [
        e["data"]["summary"] for e in events if e["kind"] == "progress" and e["data"].get("summary")
    ]
    assert summary["end"] == "cancelled" and summary["n_steps"] < 1500

    robot = wait_for(
        lambda: (r := cluster.robot())["state"] == "idle" and r, 10, "the robot to be idle"
    )
    assert robot["last_self_test"]["job_id"] == job_id and robot["last_self_test"]["passed"]
    assert f"event=cancel_requested job={job_id}" in cluster.worker_log_text()


def test_redelivered_message_does_not_run_the_job_twice(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", packaging=None)
    job_id = cluster.submit(repo)
    cluster.wait_state(job_id, {"succeeded"})
    before = cluster.events(job_id)

    sender = Celery("test_sender", broker=cluster.settings.broker_url)
    sender.conf.task_serializer = "json"
    sender.conf.accept_content = ["json"]
    sender.send_task(RUN_JOB_TASK, args=[job_id], queue=QUEUE)

    try:
        wait_for(
            lambda: f"event=claim_refused job={job_id}" in cluster.worker_log_text(),
            60,
            "the worker to refuse the redelivered job",
        )
    except AssertionError as error:
        raise AssertionError(f"{error}\n{cluster.worker_tail()}") from None
    time.sleep(1.0)
    job = cluster.job(job_id)
    assert job["state"] == "succeeded" and job["attempt"] == 1
    assert states_of(cluster.events(job_id)) == states_of(before)
    assert cluster.worker_log_text().count(f"event=claimed job={job_id} ") == 1
    assert cluster.robot()["state"] == "idle"

    # and the robot's token cannot claim it either: the server says 409
    with RobotClient(cluster.base_url, cluster.robot_tokens[ROBOT]) as robot:
        with pytest.raises(ApiError) as refused:
            robot.claim_job(job_id)
        assert refused.value.status_code == 409
        assert "succeeded" in str(refused.value.detail)
    with contextlib.suppress(Exception):
        sender.close()


def test_killed_worker_hands_its_job_back_when_it_restarts(
    cluster: Cluster, tmp_path: Path
) -> None:
    """``kill -9`` of the worker stops the job and the heartbeat together (solo pool); the
    restarted worker tells the server at registration, and the job is retried elsewhere
    (a host error, not the user's failure)."""
    repo = policy_repo(
        tmp_path / "repo", get_action="time.sleep(0.05)\nreturn np.zeros(9)", packaging=None
    )
    job_id = cluster.submit(repo, episode_length=1500)
    cluster.wait_state(job_id, {"running"}, timeout=120)
    cluster.kill_worker(ROBOT)
    last_beat = cluster.robot()["last_heartbeat_at"]
    time.sleep(3)  # the heartbeat thread died with the job
    assert cluster.robot()["last_heartbeat_at"] == last_beat

    cluster.start_worker(ROBOT)
    job = wait_for(
        lambda: (j := cluster.job(job_id))["attempt"] == 2 and j, 30, "the job to be handed back"
    )
    # its only robot is now excluded for this job: it waits in the queue for another
    assert job["state"] == "queued" and job["robot"] is None
    events = cluster.events_so_far(job_id)
    assert states_of(events)[:5] == ["queued", "preparing", "running", "host_error", "queued"]
    host_error = [e["data"] for e in events if e["kind"] == "state"][3]
    assert "restarted" in host_error["reason"]
    robot = wait_for(
        lambda: (r := cluster.robot())["state"] == "idle" and r, 10, "the robot to be idle"
    )
    assert robot["current_job_id"] is None
    assert f"event=stale_job job={job_id} robot={ROBOT}" in cluster.worker_log_text()


# -- the HTTP base: which requests are retried -----------------------------------------------


def _counting_client(status: int) -> tuple[HttpClient, list[str]]:
    seen: list[str] = []

    def answer(request: httpx.Request) -> httpx.Response:
        seen.append(request.method)
        return httpx.Response(status, json={"detail": f"answer {status}"})

    client = HttpClient(
        "http://server.invalid/api/v1",
        "tfr_x",
        retry=RetryPolicy(attempts=3, backoff_s=0.0),
        transport=httpx.MockTransport(answer),
    )
    return client, seen


def test_only_safe_requests_are_retried() -> None:
    client, seen = _counting_client(503)
    for method, safe, tries in [
        ("GET", None, 3),
        ("PUT", None, 3),
        ("POST", None, 1),
        ("POST", True, 3),
    ]:
        seen.clear()
        with pytest.raises(ApiError) as error:
            client.request(method, "/x", safe_to_retry=safe)
        assert error.value.status_code == 503 and error.value.detail == "answer 503"
        assert len(seen) == tries, (method, safe)
    client, seen = _counting_client(409)
    with pytest.raises(ApiError) as refused:
        client.request("PUT", "/x")
    assert refused.value.status_code == 409 and len(seen) == 1  # a refusal is final


def test_unreachable_server_names_the_url() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    client = HttpClient(url, retry=RetryPolicy(attempts=2, backoff_s=0.0))
    with pytest.raises(ServerUnreachable) as error:
        client.request("GET", "/api/v1/healthz")
    assert f"{url}/api/v1/healthz" in str(error.value)
