"""The dashboard's server side: its pages and static files, stream tickets, and the live
snapshot stream (who may see what), on SQLite and PostgreSQL with the real app."""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
from server_fixtures import API, Cluster, UserHandle, Worker

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.api import dashboard, deps
from trifinger_cluster.server.models import ApiToken, Role, utcnow

DASH = f"{API}/dashboard"


@pytest.fixture(autouse=True)
def _fast_snapshots(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dashboard, "SNAPSHOT_INTERVAL_S", 0.05)


def sse(text: str) -> list[tuple[str, Any]]:
    """(event, data) of each event in a text/event-stream body."""
    events = []
    for frame in text.split("\n\n"):
        kind, data = "message", []
        for line in frame.splitlines():
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                data.append(line[5:].strip())
        if data:
            events.append((kind, json.loads("\n".join(data))))
    return events


def snapshots(text: str) -> list[dict[str, Any]]:
    return [data for kind, data in sse(text) if kind == "snapshot"]


def ticket(cluster: Cluster, user: UserHandle, scope: str | None = None) -> dict[str, Any]:
    params = {} if scope is None else {"scope": scope}
    response = cluster.client.post(f"{DASH}/ticket", params=params, headers=user.headers)
    assert response.status_code == 200, response.text
    answer: dict[str, Any] = response.json()
    return answer


def stream(cluster: Cluster, url: str, n: int = 1, **kwargs: Any) -> Any:
    # open streams share a snapshot for one interval: wait it out, so the data is new
    time.sleep(dashboard.SNAPSHOT_INTERVAL_S * 1.2)
    separator = "&" if "?" in url else "?"
    return cluster.client.get(f"{url}{separator}limit={n}", **kwargs)


def checks(joint_error: float, threshold: float = 0.2) -> list[dict[str, Any]]:
    """Self-test checks in the worker's format (``worker/self_test.py``)."""
    return [
        {
            "name": f"reach_pose_{i}",
            "passed": joint_error * (1 + i / 10) <= threshold,
            "value": joint_error * (1 + i / 10),
            "threshold": threshold,
            "bound": "max",
            "detail": "",
        }
        for i in range(3)
    ] + [
        {"name": "end_stop_0", "passed": True, "value": 5.0, "threshold": 0.2, "bound": "min"},
    ]


def self_test(worker: Worker, joint_error: float, job_id: int | None = None) -> None:
    body_checks = checks(joint_error)
    passed = all(c["passed"] for c in body_checks)
    response = worker.client.post(
        f"{API}/internal/robots/self-test",
        params={} if job_id is None else {"job_id": job_id},
        headers=worker.headers,
        json={"passed": passed, "summary": "ok" if passed else "failed", "checks": body_checks},
    )
    assert response.status_code == 204, response.text


# -- pages ------------------------------------------------------------------------------


def test_pages_and_static_files_are_served(cluster: Cluster) -> None:
    for path, script in (
        ("/dashboard", "fleet.js"),
        ("/dashboard/jobs/7", "job.js"),
        ("/dashboard/leaderboard", "leaderboard.js"),
        ("/dashboard/collections", "collections.js"),
    ):
        page = cluster.client.get(path)
        assert page.status_code == 200, path
        assert page.headers["content-type"].startswith("text/html")
        assert f"/dashboard/static/{script}" in page.text
        assert "script-src 'self'" in page.headers["content-security-policy"]
    assert cluster.client.get("/dashboard/").status_code == 200
    for name, kind in (
        ("fleet.js", "text/javascript"),
        ("job.js", "text/javascript"),
        ("leaderboard.js", "text/javascript"),
        ("collections.js", "text/javascript"),
        ("collection_dataset.js", "text/javascript"),
        ("collections_format.js", "text/javascript"),
        ("common.js", "text/javascript"),
        ("style.css", "text/css"),
    ):
        response = cluster.client.get(f"/dashboard/static/{name}")
        assert response.status_code == 200, name
        assert response.headers["content-type"].startswith(kind)
    # only the dashboard's own files, by name: nothing else on disk
    for name in ("nothing.js", "..%2Fapi%2Fdashboard.py", "%2E%2E%2Fapp.py"):
        assert cluster.client.get(f"/dashboard/static/{name}").status_code == 404, name
    assert cluster.client.get("/dashboard/static/../app.py").status_code == 404
    assert cluster.client.get("/dashboard/jobs/not-a-number").status_code == 422


def test_pages_use_no_inline_script_and_no_inner_html(cluster: Cluster) -> None:
    """The pages rely on a strict CSP and on building the DOM from text only."""
    for name in ("index.html", "job.html", "leaderboard.html", "collections.html"):
        text = (dashboard.STATIC_DIR / name).read_text()
        assert "<script>" not in text and "style=" not in text and "onclick" not in text
    scripts = sorted(dashboard.STATIC_DIR.glob("*.js"))
    assert {"job.js", "job_videos.js", "common.js"} <= {p.name for p in scripts}
    for path in scripts:
        name, text = path.name, path.read_text()
        assert "innerHTML" not in text and "insertAdjacentHTML" not in text, name
        assert "eval(" not in text, name


# -- authentication ---------------------------------------------------------------------


def test_the_stream_needs_a_valid_ticket_or_token(cluster: Cluster) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    worker = cluster.robot("sim-1")
    assert cluster.client.get(f"{DASH}/events").status_code == 401
    assert cluster.client.post(f"{DASH}/ticket").status_code == 401
    # a robot's token is not a user's
    assert cluster.client.post(f"{DASH}/ticket", headers=worker.headers).status_code == 401
    # no ?token=: the API token is never accepted in the URL
    refused = cluster.client.get(f"{DASH}/events", params={"token": operator.token, "limit": 1})
    assert refused.status_code == 401

    good = ticket(cluster, operator)
    assert good["scope"] == "fleet" and good["expires_in"] == deps.TICKET_TTL_S
    assert good["url"] == f"{DASH}/events?ticket={good['ticket']}"
    body, _, signature = good["ticket"].partition(".")
    for bad in (
        "nonsense",
        f"{body}.{'A' * len(signature)}",
        f"{body}x.{signature}",
        f"{deps._b64(b'{}')}.{signature}",
    ):
        response = stream(cluster, f"{DASH}/events?ticket={bad}")
        assert response.status_code == 401, bad
        assert "ticket" in response.json()["detail"]
    # signed with another pepper: not ours
    other = cluster.settings.model_copy(update={"token_pepper": "another"})
    caller = deps.Caller(operator.id, operator.name, "operator", 1)
    foreign = deps.issue_ticket(other, caller, "fleet")
    assert stream(cluster, f"{DASH}/events?ticket={foreign}").status_code == 401

    ok = stream(cluster, good["url"], n=2)
    assert ok.status_code == 200
    assert ok.headers["content-type"].startswith("text/event-stream")
    events = sse(ok.text)
    assert events[0] == ("hello", {"scope": "fleet"})
    assert [kind for kind, _ in events[1:]] == ["snapshot", "snapshot"]
    # a ticket can be used again within its minute (EventSource reconnects with it) ...
    assert stream(cluster, good["url"]).status_code == 200
    # ... and a bearer header works too (scripts)
    assert stream(cluster, f"{DASH}/events", headers=operator.headers).status_code == 200


def test_an_expired_ticket_is_refused(cluster: Cluster, monkeypatch: pytest.MonkeyPatch) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    url = ticket(cluster, operator)["url"]
    later = time.time() + deps.TICKET_TTL_S + 1
    monkeypatch.setattr(deps.time, "time", lambda: later)
    response = stream(cluster, url)
    assert response.status_code == 401
    assert "expired" in response.json()["detail"]


def test_a_revoked_token_ends_its_tickets(cluster: Cluster) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    url = ticket(cluster, operator)["url"]
    with cluster.db.write() as session:
        for token in session.query(ApiToken).filter(ApiToken.user_id == operator.id):
            token.revoked_at = utcnow()
    response = stream(cluster, url)
    assert response.status_code == 401
    assert "revoked" in response.json()["detail"]


def test_a_revoked_token_ends_an_open_stream(
    cluster: Cluster, monkeypatch: pytest.MonkeyPatch
) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    monkeypatch.setattr(dashboard, "RECHECK_S", 0.0)
    url = ticket(cluster, operator)["url"]
    revoke_after = [2]
    real_reload = dashboard.reload_caller

    def reload_then_revoke(*args: Any) -> Any:
        revoke_after[0] -= 1
        if revoke_after[0] == 0:
            with cluster.db.write() as session:
                for token in session.query(ApiToken).filter(ApiToken.user_id == operator.id):
                    token.revoked_at = utcnow()
        return real_reload(*args)

    monkeypatch.setattr(dashboard, "reload_caller", reload_then_revoke)
    response = stream(cluster, url, n=50)
    assert response.status_code == 200
    events = sse(response.text)
    assert events[-1] == ("end", {"reason": "unauthorized"})
    assert len(snapshots(response.text)) < 50


def test_the_stream_ends_for_a_reconnect(cluster: Cluster, monkeypatch: pytest.MonkeyPatch) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    monkeypatch.setattr(dashboard, "STREAM_MAX_S", 0.0)
    response = stream(cluster, ticket(cluster, operator)["url"], n=5)
    assert sse(response.text)[-1] == ("end", {"reason": "reconnect"})


def test_who_am_i(cluster: Cluster) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    alice = cluster.user("alice")
    assert cluster.client.get(f"{DASH}/me").status_code == 401
    me = cluster.client.get(f"{DASH}/me", headers=operator.headers).json()
    assert me == {"name": "olga", "role": "operator", "operator": True}
    me = cluster.client.get(f"{DASH}/me", headers=alice.headers).json()
    assert me == {"name": "alice", "role": "researcher", "operator": False}


# -- what the snapshots say, and to whom ------------------------------------------------


def _busy_cluster(cluster: Cluster) -> dict[str, Any]:
    """Two researchers' jobs: alice's running on sim-1, bob's failed; self-tests on sim-1."""
    operator = cluster.user("olga", Role.OPERATOR)
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    sim1 = cluster.robot("sim-1")
    sim2 = cluster.robot("sim-2")
    for error in (0.01, 0.03, 0.02):
        self_test(sim1, error)
    bob_job = cluster.submit_ok(bob)
    alice_job = cluster.submit_ok(alice)
    alice_waiting = cluster.submit_ok(alice)
    sent = cluster.dispatch()
    assigned = {a.job_id: a.robot_name for a in sent}
    workers = {"sim-1": sim1, "sim-2": sim2}
    # bob's job fails on its robot; alice's runs with progress
    bob_worker = workers[assigned[bob_job]]
    bob_worker.run_to(bob_job, JobStatus.FAILED, message="policy crashed: ValueError")
    alice_worker = workers[assigned[alice_job]]
    assert alice_worker.claim(alice_job).status_code == 200
    assert alice_worker.report(alice_job, JobStatus.RUNNING).status_code == 204
    assert alice_worker.progress(alice_job, 2, 150, 300).status_code == 204
    return {
        "operator": operator,
        "alice": alice,
        "bob": bob,
        "alice_job": alice_job,
        "alice_waiting": alice_waiting,
        "alice_robot": assigned[alice_job],
        "bob_job": bob_job,
        "sim1": sim1,
    }


def test_an_operator_sees_the_whole_fleet(cluster: Cluster) -> None:
    setup = _busy_cluster(cluster)
    response = stream(cluster, ticket(cluster, setup["operator"])["url"])
    (snap,) = snapshots(response.text)
    assert snap["scope"] == "fleet" and snap["user"]["name"] == "olga"
    robots = {r["name"]: r for r in snap["robots"]}
    assert set(robots) == {"sim-1", "sim-2"}
    history = robots["sim-1"]["self_tests"]
    # the sparkline: each self-test's largest reach_pose value (1.2 x the first), in order
    assert [round(p["value"], 4) for p in history] == [0.012, 0.036, 0.024]
    assert {p["threshold"] for p in history} == {0.2}
    assert all(p["passed"] for p in history)
    assert robots["sim-1"]["last_self_test"]["passed"] is True
    busy = robots[setup["alice_robot"]]
    assert busy["state"] == "busy"
    job = busy["current_job"]
    assert job["id"] == setup["alice_job"] and job["user"] == "alice"
    assert job["progress"]["episode"] == 2 and job["progress"]["step"] == 150
    n = job["progress"]["n_episodes"]
    assert job["progress"]["fraction"] == pytest.approx((1 + 0.5) / n, abs=1e-3)
    assert [j["id"] for j in snap["running"]] == [setup["alice_job"]]
    failures = {j["id"]: j for j in snap["failures"]}
    assert failures[setup["bob_job"]]["state"] == "failed"
    assert "ValueError" in failures[setup["bob_job"]]["error"]
    queue = {q["user"]: q for q in snap["queue"]}
    assert queue["alice"]["running"] == 1
    assert queue["alice"]["queued"] + queue["alice"]["dispatched"] == 1
    assert "bob" not in queue  # nothing open
    assert snap["alerts"] == []


def test_a_researcher_sees_only_their_own_jobs(cluster: Cluster) -> None:
    setup = _busy_cluster(cluster)
    alice, bob = setup["alice"], setup["bob"]
    # fleet-wide data is refused, by ticket and by header
    refused = cluster.client.post(f"{DASH}/ticket", params={"scope": "fleet"}, headers=bob.headers)
    assert refused.status_code == 403
    assert "operators" in refused.json()["detail"]
    refused = stream(cluster, f"{DASH}/events?scope=fleet", headers=bob.headers)
    assert refused.status_code == 403
    assert (
        cluster.client.get(f"{DASH}/snapshot", params={"scope": "fleet"}, headers=bob.headers)
    ).status_code == 403

    own = ticket(cluster, bob)
    assert own["scope"] == "own"
    (snap,) = snapshots(stream(cluster, own["url"]).text)
    assert snap["scope"] == "own"
    text = json.dumps(snap)
    assert "alice" not in text  # not her jobs, not her name on a robot
    assert "alerts" not in snap
    for robot in snap["robots"]:
        assert "self_tests" not in robot  # the history is the operators'
        assert robot["current_job"] is None  # alice's job, on a robot: only its id shows
    assert [j["id"] for j in snap["failures"]] == [setup["bob_job"]]
    assert snap["running"] == [] and snap["queued"] == []
    assert snap["queue"] == []

    (mine,) = snapshots(stream(cluster, ticket(cluster, alice)["url"]).text)
    assert [j["id"] for j in mine["running"]] == [setup["alice_job"]]
    assert [j["id"] for j in mine["queued"]] == [setup["alice_waiting"]]
    assert "bob" not in json.dumps(mine)
    busy = {r["name"]: r for r in mine["robots"]}[setup["alice_robot"]]
    assert busy["current_job"]["id"] == setup["alice_job"]


def test_snapshots_follow_changes_live(cluster: Cluster) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    worker = cluster.robot("sim-1")
    url = ticket(cluster, operator)["url"]
    (before,) = snapshots(stream(cluster, url).text)
    assert before["robots"][0]["self_tests"] == []
    self_test(worker, 0.5)  # over the threshold: fails, deactivates and alerts
    (after,) = snapshots(stream(cluster, url).text)
    robot = after["robots"][0]
    assert robot["state"] == "deactivated"
    assert robot["self_tests"][-1]["passed"] is False
    assert robot["self_tests"][-1]["value"] == pytest.approx(0.6)
    (alert,) = after["alerts"]
    assert alert["robot"] == "sim-1"
    # acknowledged, it leaves the open alerts
    acked = cluster.client.post(f"{API}/alerts/{alert['id']}/ack", headers=operator.headers)
    assert acked.status_code == 200, acked.text
    (later,) = snapshots(stream(cluster, url).text)
    assert later["alerts"] == []


def test_open_streams_share_one_snapshot_per_interval(
    cluster: Cluster, monkeypatch: pytest.MonkeyPatch
) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    cluster.robot("sim-1")
    built = []
    real = dashboard.build_snapshot

    def counting(*args: Any) -> Any:
        built.append(args[2])
        return real(*args)

    monkeypatch.setattr(dashboard, "build_snapshot", counting)
    monkeypatch.setattr(dashboard, "SNAPSHOT_INTERVAL_S", 30.0)
    url = ticket(cluster, operator)["url"]
    for _ in range(3):
        assert len(snapshots(cluster.client.get(f"{url}&limit=1").text)) == 1
    assert built == ["fleet"]  # three viewers within one interval: built once


def test_the_snapshot_endpoint(cluster: Cluster) -> None:
    operator = cluster.user("olga", Role.OPERATOR)
    alice = cluster.user("alice")
    cluster.robot("sim-1")
    assert cluster.client.get(f"{DASH}/snapshot").status_code == 401
    fleet = cluster.client.get(f"{DASH}/snapshot", headers=operator.headers).json()
    assert fleet["scope"] == "fleet" and fleet["robots"][0]["name"] == "sim-1"
    own = cluster.client.get(f"{DASH}/snapshot", headers=alice.headers).json()
    assert own["scope"] == "own"
