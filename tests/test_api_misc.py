"""Health, the OpenAPI schema, the internal API's guards, the API under concurrency (a
locked SQLite database, many submissions at once), and what the fleet views cost the
database, on SQLite and PostgreSQL."""

from __future__ import annotations

import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import server_fixtures as sf
from fastapi.testclient import TestClient
from server_fixtures import API, Cluster, ClusterFactory, UserHandle
from sqlalchemy import event

from trifinger_cluster.policy_interface.protocol.names import API_PREFIX, JobStatus
from trifinger_cluster.server import api as api_package
from trifinger_cluster.server.api import dashboard
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.models import Role


def test_health_and_readiness(cluster: Cluster) -> None:
    assert cluster.client.get("/healthz").json() == {"status": "ok"}
    ready = cluster.client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {"status": "ready"}


def test_readyz_is_503_when_the_schema_is_missing(tmp_path: Path) -> None:
    settings = sf.test_settings(f"sqlite:///{tmp_path / 'empty.db'}", tmp_path / "artifacts")
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        response = client.get("/readyz")
        assert response.status_code == 503
        assert "database not ready" in response.json()["detail"]
        client.app.state.db.dispose()  # type: ignore[attr-defined]


def test_openapi_has_stable_operation_ids(cluster: Cluster) -> None:
    schema = cluster.client.get("/openapi.json").json()
    operations = {
        op["operationId"]: (method.upper(), path)
        for path, item in schema["paths"].items()
        for method, op in item.items()
    }
    assert operations["submit_job"] == ("POST", f"{API}/jobs")
    assert operations["list_jobs"] == ("GET", f"{API}/jobs")
    assert operations["get_job"] == ("GET", f"{API}/jobs/{{job_id}}")
    assert operations["cancel_job"] == ("POST", f"{API}/jobs/{{job_id}}/cancel")
    assert operations["job_events"] == ("GET", f"{API}/jobs/{{job_id}}/events")
    assert operations["list_artifacts"] == ("GET", f"{API}/jobs/{{job_id}}/artifacts")
    assert operations["download_artifact"] == ("GET", f"{API}/jobs/{{job_id}}/artifacts/{{name}}")
    assert operations["create_evaluation"] == ("POST", f"{API}/evaluations")
    assert operations["get_evaluation"] == ("GET", f"{API}/evaluations/{{evaluation_id}}")
    assert operations["list_robots"] == ("GET", f"{API}/robots")
    assert operations["healthz"] == ("GET", "/healthz")
    assert operations["readyz"] == ("GET", "/readyz")
    for name in (
        "register_robot",
        "robot_heartbeat",
        "claim_job",
        "report_state",
        "report_progress",
        "report_logs",
        "report_self_test",
        "upload_artifact",
    ):
        assert operations[name][1].startswith(f"{API}/internal/"), name
    # every operation has a hand-given id (no generated "submit_job_api_v1_jobs_post")
    assert all("_api_v1_" not in op_id for op_id in operations), sorted(operations)


def test_the_api_prefix_is_written_in_one_place(cluster: Cluster) -> None:
    """The routers are put together once, under API_PREFIX (``server/api/__init__.py``):
    no route module writes the prefix, and the dashboard's scripts take it from one
    constant."""
    for module in Path(api_package.__file__).parent.glob("*.py"):
        assert API_PREFIX not in module.read_text(), module.name
    scripts = {p.name: p.read_text() for p in dashboard.STATIC_DIR.glob("*.js")}
    assert [name for name, text in scripts.items() if API_PREFIX in text] == ["common.js"]
    paths = cluster.client.get("/openapi.json").json()["paths"]
    at_root = [path for path in paths if not path.startswith(f"{API_PREFIX}/")]
    assert sorted(at_root) == ["/healthz", "/readyz"]


def test_robots_list_needs_a_user_token(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    assert cluster.client.get(f"{API}/robots").status_code == 401
    listed = cluster.client.get(f"{API}/robots", headers=alice.headers).json()
    assert [(r["name"], r["state"]) for r in listed["data"]] == [("r1", "idle")]
    register = cluster.client.post(
        f"{API}/internal/robots/register", json={"backend": "real"}, headers=worker.headers
    )
    assert register.status_code == 200
    assert register.json()["state"] == "idle"
    listed = cluster.client.get(f"{API}/robots", headers=alice.headers).json()
    assert listed["data"][0]["backend"] == "real"


def test_internal_api_acts_only_on_the_robots_own_jobs(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    job_id = cluster.submit_ok(alice, robot="r1")
    cluster.dispatch()
    assert r1.claim(job_id).status_code == 200
    assert r2.report(job_id, "failed").status_code == 404
    assert r2.progress(job_id, 1, 1, 10).status_code == 404
    assert r2.logs(job_id, ["forged"]).status_code == 404
    assert cluster.job_row(job_id).state is JobStatus.PREPARING
    assert all(e.get("line") != "forged" for e in cluster.events(job_id))
    # a retried report of the same state is harmless
    assert r1.report(job_id, "running").status_code == 204
    assert r1.report(job_id, "running").status_code == 204
    assert [e["to"] for e in cluster.events(job_id, "state")] == [
        "queued",
        "preparing",
        "running",
    ]
    # malformed worker reports are field errors, not 500s
    bad = cluster.client.post(
        f"{API}/internal/jobs/{job_id}/state", json={"state": "exploded"}, headers=r1.headers
    )
    assert bad.status_code == 422
    assert bad.json()["detail"][0]["loc"] == ["body", "state"]
    long_log = "x" * 5000
    assert r1.logs(job_id, [long_log]).status_code == 204
    assert max(len(e.get("line", "")) for e in cluster.events(job_id, "log")) == 2000


@pytest.mark.parametrize(
    "path, state",
    [
        (["running"], "queued"),
        ([], "self_test"),
        ([], "succeeded"),
        (["running", "self_test"], "running"),
    ],
)
def test_worker_report_of_an_illegal_move_is_409(
    cluster: Cluster, path: list[str], state: str
) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    for step in path:
        assert r1.report(job_id, step).status_code == 204
    response = r1.report(job_id, state)
    assert response.status_code == 409, response.text
    assert "is not allowed" in response.json()["detail"]
    assert cluster.job_row(job_id).state.value == (path[-1] if path else "preparing")


def test_operator_may_cancel_anyones_job(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    operator = cluster.user("olga", Role.OPERATOR)
    job_id = cluster.submit_ok(alice)
    response = cluster.cancel(operator, job_id)
    assert response.status_code == 200
    assert response.json()["state"] == "cancelled"
    assert cluster.job_row(job_id).error == "cancelled by olga"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_api_waits_for_a_locked_sqlite_database(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster()
    alice = cluster.user("alice")
    path = cluster.settings.database_url.removeprefix("sqlite:///")
    holder = sqlite3.connect(path, isolation_level=None, timeout=5)
    holder.execute("BEGIN IMMEDIATE")
    holder.execute("UPDATE users SET email = 'locked@example.org' WHERE name = 'alice'")
    results: dict[str, object] = {}

    def submit() -> None:
        started = time.monotonic()
        response = cluster.submit(alice)
        results["status"] = response.status_code
        results["body"] = response.json()
        results["waited"] = time.monotonic() - started

    thread = threading.Thread(target=submit)
    thread.start()
    # reads go on while the writer waits (WAL)
    assert cluster.client.get(f"{API}/jobs", headers=alice.headers).status_code == 200
    time.sleep(1.0)
    assert thread.is_alive(), results  # still waiting for the lock, not failed
    holder.execute("COMMIT")
    holder.close()
    thread.join(timeout=30)
    assert results["status"] == 202, results
    assert results["waited"] >= 0.9  # type: ignore[operator]
    assert cluster.get_job(alice, results["body"]["id"])["state"] == "queued"  # type: ignore[index]


def test_concurrent_submissions_all_succeed(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10)
    users = [cluster.user(f"user{i}") for i in range(4)]
    cluster.robot("r1")
    cluster.robot("r2")

    def submit(index: int) -> int:
        user = users[index % len(users)]
        with TestClient(cluster.client.app) as client:
            response = client.post(
                f"{API}/jobs",
                json={"repository": sf.REPOSITORY, "ref": f"v{index}", "task": "push"},
                headers=user.headers,
            )
        assert response.status_code == 202, response.text
        job_id: int = response.json()["id"]
        return job_id

    def dispatch_rounds() -> None:
        for _ in range(5):
            cluster.dispatch()

    with ThreadPoolExecutor(max_workers=8) as pool:
        dispatching = pool.submit(dispatch_rounds)
        ids = list(pool.map(submit, range(16)))
        dispatching.result()
    assert len(set(ids)) == 16
    operator = cluster.user("olga", Role.OPERATOR)
    listed = cluster.client.get(f"{API}/jobs", params={"limit": 100}, headers=operator.headers)
    assert listed.json()["count"] == 16
    cluster.dispatch()
    # whatever interleaving: never two jobs for one robot
    robots = [a.robot_name for a in cluster.sent]
    assert len(robots) == len(set(robots)) <= 2


# -- what the fleet views cost ------------------------------------------------------------


def _grow_fleet(cluster: Cluster, operator: UserHandle, researcher: UserHandle, n: int) -> None:
    """``n`` more robots, each with everything a fleet view shows beside a robot: two
    self-tests and an operator's pending command; every second one runs a job, the
    others were deactivated by a failed self-test (an open alert)."""
    start = len(cluster.client.get(f"{API}/robots", headers=operator.headers).json()["data"])
    for i in range(start, start + n):
        name = f"r{i:02d}"
        worker = cluster.robot(name)
        for _ in range(2):
            assert worker.self_test(True).status_code == 204
        asked = cluster.client.post(f"{API}/robots/{name}/selftest", headers=operator.headers)
        assert asked.status_code == 200, asked.text
        if i % 2:
            assert worker.self_test(False, "reach_pose_0 over its threshold").status_code == 204
            continue
        job_id = cluster.submit_ok(researcher, robot=name)
        assert [a.robot_name for a in cluster.dispatch()] == [name]
        assert worker.claim(job_id).status_code == 200
        assert worker.report(job_id, JobStatus.RUNNING).status_code == 204


def _statements(cluster: Cluster, path: str, user: UserHandle) -> int:
    """The SQL statements answering ``GET path`` (the server's own threads, which beat and
    send alerts in the background, are not counted)."""
    seen: list[str] = []

    def count(*args: Any) -> None:
        if not threading.current_thread().name.startswith("trifinger-"):
            seen.append(args[2])

    event.listen(cluster.db.engine, "before_cursor_execute", count)
    try:
        response = cluster.client.get(f"{API}{path}", headers=user.headers)
    finally:
        event.remove(cluster.db.engine, "before_cursor_execute", count)
    assert response.status_code == 200, response.text
    return len(seen)


def test_the_fleet_views_cost_the_same_for_2_and_for_20_robots(
    make_cluster: ClusterFactory,
) -> None:
    cluster = make_cluster(max_running_jobs_per_user=100)
    operator = cluster.user("olga", Role.OPERATOR)
    researcher = cluster.user("alice")
    views = {
        "/robots": researcher,
        "/operators/robots": operator,
        "/dashboard/snapshot?scope=fleet": operator,
        "/dashboard/snapshot?scope=own": researcher,
    }
    _grow_fleet(cluster, operator, researcher, 2)
    few = {path: _statements(cluster, path, user) for path, user in views.items()}
    _grow_fleet(cluster, operator, researcher, 18)
    many = {path: _statements(cluster, path, user) for path, user in views.items()}
    assert many == few
    # what the 20 robots look like: every part was there to be loaded
    fleet = cluster.client.get(f"{API}/operators/robots", headers=operator.headers).json()
    robots = fleet["data"]
    assert len(robots) == 20
    assert sum(r["current_job"] is not None for r in robots) == 10
    assert sum(r["open_alerts"] for r in robots) == 10
    assert all(len(r["pending_commands"]) == 1 for r in robots)
    assert all(r["last_self_test"] is not None for r in robots)
