"""``GET /metrics``: scraped over real HTTP (uvicorn on a free port) and parsed with
prometheus_client's own parser."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from served_app import serve_in_thread
from server_fixtures import Cluster, ClusterFactory

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.app import create_app

#: the scraper's token (Prometheus sends it as its bearer token)
SCRAPE_TOKEN = secrets.token_urlsafe(32)
SCRAPER = {"Authorization": f"Bearer {SCRAPE_TOKEN}"}


@pytest.fixture
def served(make_cluster: ClusterFactory) -> Iterator[tuple[Cluster, str]]:
    cluster = make_cluster(alert_delivery_interval_s=0, metrics_token=SCRAPE_TOKEN)
    with serve_in_thread(create_app(cluster.settings, cluster.db)) as url:
        yield cluster, url


def scrape(url: str) -> dict[str, list[Any]]:
    response = httpx.get(f"{url}/metrics", headers=SCRAPER, timeout=10)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain")
    samples: dict[str, list[Any]] = {}
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            samples.setdefault(sample.name, []).append(sample)
    return samples


def value(samples: dict[str, list[Any]], name: str, **labels: str) -> float:
    found = [s.value for s in samples.get(name, []) if s.labels == labels]
    assert len(found) == 1, (name, labels, samples.get(name))
    result: float = found[0]
    return result


def test_only_the_scraper_reads_the_metrics(served: tuple[Cluster, str]) -> None:
    """The metrics name users (their queues) and robots: without the scrape token, or
    with a user's own token, nothing is told."""
    cluster, url = served
    alice = cluster.user("alice")
    cluster.submit_ok(alice)
    unscheme = {"Authorization": SCRAPE_TOKEN}
    for headers in ({}, {"Authorization": "Bearer wrong"}, alice.headers, unscheme):
        refused = httpx.get(f"{url}/metrics", headers=headers, timeout=10)
        assert refused.status_code == 401, refused.text
        assert refused.headers["www-authenticate"] == "Bearer"
        assert "alice" not in refused.text and "needs the scrape token" in refused.text
    assert 'user="alice"' in httpx.get(f"{url}/metrics", headers=SCRAPER, timeout=10).text


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_without_a_scrape_token_the_metrics_are_closed(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(alert_delivery_interval_s=0)
    cluster.submit_ok(cluster.user("alice"))
    with serve_in_thread(create_app(cluster.settings, cluster.db)) as url:
        closed = httpx.get(f"{url}/metrics", headers=SCRAPER, timeout=10)
    assert closed.status_code == 403
    assert "set TRIFINGER_METRICS_TOKEN" in closed.text and "alice" not in closed.text


def test_metrics_from_the_database(served: tuple[Cluster, str]) -> None:
    cluster, url = served
    empty = scrape(url)
    assert value(empty, "trifinger_jobs", state="queued") == 0

    alice, bob = cluster.user("alice"), cluster.user("bob")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    done = cluster.submit_ok(alice)
    cluster.dispatch()
    (assigned,) = [w for w in (r1, r2) if cluster.job_row(done).robot_id == w.id]
    assert assigned.claim(done).status_code == 200
    assigned.report(done, "running")
    summary = {
        "episode_index": 0,
        "late_steps": 3,
        "policy_latency_p50_ms": 0.4,
        "policy_latency_p99_ms": 3.0,
    }
    progress = assigned._post(
        f"/jobs/{done}/progress",
        json={"episode": 1, "step": 10, "episode_length": 10, "summary": summary},
    )
    assert progress.status_code == 204
    assigned.report(done, "self_test")
    assigned.report(done, "succeeded", results={"late_steps": 3, "n_episodes": 1})
    for _ in range(2):
        cluster.submit_ok(bob)
    cluster.submit_ok(alice)
    fail = assigned._post(
        "/robots/self-test", json={"passed": False, "summary": "bad", "checks": []}
    )
    assert fail.status_code == 204
    # the other robot is busy with one of the queued jobs
    cluster.dispatch()

    samples = scrape(url)
    assert value(samples, "trifinger_jobs", state="succeeded") == 1
    queued = value(samples, "trifinger_jobs", state="queued")
    assert queued == 3
    assert (
        value(samples, "trifinger_queue_length", user="bob")
        + value(samples, "trifinger_queue_length", user="alice")
        == 3
    )
    assert value(samples, "trifinger_robots", state="deactivated") == 1
    assert value(samples, "trifinger_robots", state="busy") == 1
    name = cluster.robot_row(assigned.id).name
    assert value(samples, "trifinger_robot_state", robot=name, state="deactivated") == 1
    assert (
        value(samples, "trifinger_job_duration_seconds_count", task="push", state="succeeded") == 1
    )
    assert value(samples, "trifinger_job_stage_duration_seconds_count", stage="running") == 1
    assert value(samples, "trifinger_job_stage_duration_seconds_count", stage="queued") == 1
    # latencies in seconds: 0.4 ms falls in the 0.5 ms bucket, 3 ms in the 5 ms one
    assert value(samples, "trifinger_policy_latency_seconds_count", percentile="p50") == 1
    buckets = "trifinger_policy_latency_seconds_bucket"
    assert value(samples, buckets, percentile="p50", le="0.0005") == 1
    assert value(samples, buckets, percentile="p99", le="0.002") == 0
    assert value(samples, buckets, percentile="p99", le="0.005") == 1
    assert value(samples, "trifinger_policy_latency_seconds_sum", percentile="p99") == 0.003
    assert value(samples, "trifinger_late_steps_total", robot=name) == 3
    assert value(samples, "trifinger_self_test_failures_total", robot=name) == 1
    assert value(samples, "trifinger_self_tests_total", robot=name) == 1
    other = "r2" if name == "r1" else "r1"
    assert value(samples, "trifinger_self_test_failures_total", robot=other) == 0
    assert value(samples, "trifinger_alerts_open", kind="self_test_failed") == 1
    assert cluster.job_row(done).state is JobStatus.SUCCEEDED
