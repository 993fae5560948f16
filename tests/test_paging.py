"""Keyset paging of ``GET /jobs``: ``before_id`` and ``next_before_id``, on SQLite and
PostgreSQL. Walking the pages while jobs arrive repeats none and misses none of those
that were there when the walk began; a page key the database cannot hold is a 422 that
says what to send."""

from __future__ import annotations

from typing import Any

import pytest
from server_fixtures import API, Cluster, ClusterFactory, UserHandle

from trifinger_cluster.server.models import Role

MAX_ID = 2**31 - 1


@pytest.fixture
def cluster(make_cluster: ClusterFactory) -> Cluster:
    return make_cluster(max_queued_jobs_per_user=100)


def _page(cluster: Cluster, user: UserHandle, **params: Any) -> dict[str, Any]:
    response = cluster.client.get(f"{API}/jobs", params=params, headers=user.headers)
    assert response.status_code == 200, response.text
    page: dict[str, Any] = response.json()
    return page


def _walk(cluster: Cluster, user: UserHandle, between: Any = None, **params: Any) -> list[int]:
    """Every page's job ids, following next_before_id; ``between()`` runs between pages."""
    seen: list[int] = []
    before_id = None
    while True:
        extra = {} if before_id is None else {"before_id": before_id}
        page = _page(cluster, user, **params, **extra)
        seen += [job["id"] for job in page["data"]]
        before_id = page["next_before_id"]
        if before_id is None:
            return seen
        assert before_id == seen[-1]
        if between is not None:
            between()


def test_walking_the_pages_while_jobs_arrive(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    operator = cluster.user("olga", Role.OPERATOR)
    there = [cluster.submit_ok(alice if i % 3 else bob) for i in range(11)]
    arrived: list[int] = []

    def submit_two() -> None:
        arrived.extend(cluster.submit_ok(alice) for _ in range(2))

    seen = _walk(cluster, operator, submit_two, limit=3)
    assert len(arrived) == 2 * 3  # a job arrived before each page after the first
    assert len(seen) == len(set(seen)), seen  # no job twice
    assert seen == sorted(there, reverse=True)  # every job that was there, newest first
    # the first page after a walk starts with the newest job
    assert _page(cluster, operator, limit=3)["data"][0]["id"] == max(arrived)


def test_offset_paging_repeats_a_job_when_one_arrives(cluster: Cluster) -> None:
    """Why the client should page with before_id: the same walk by offset repeats."""
    alice = cluster.user("alice")
    there = [cluster.submit_ok(alice) for _ in range(4)]
    first = [j["id"] for j in _page(cluster, alice, limit=2)["data"]]
    assert first == [there[3], there[2]]
    cluster.submit_ok(alice)
    by_offset = [j["id"] for j in _page(cluster, alice, limit=2, offset=2)["data"]]
    assert by_offset == [there[2], there[1]]  # there[2] again
    by_key = [j["id"] for j in _page(cluster, alice, limit=2, before_id=first[-1])["data"]]
    assert by_key == [there[1], there[0]]


def test_pages_keep_their_filters_and_count(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    mine = [cluster.submit_ok(alice) for _ in range(5)]
    cluster.submit_ok(bob)
    assert cluster.cancel(alice, mine[1]).status_code == 200
    assert cluster.cancel(alice, mine[3]).status_code == 200
    # a researcher's pages hold only their own jobs
    assert _walk(cluster, alice, limit=2) == sorted(mine, reverse=True)
    # the state filter holds on every page; count is the whole filtered list's
    first = _page(cluster, alice, state="queued", limit=2)
    assert first["count"] == 3
    assert [j["id"] for j in first["data"]] == [mine[4], mine[2]]
    last = _page(cluster, alice, state="queued", limit=2, before_id=first["next_before_id"])
    assert [j["id"] for j in last["data"]] == [mine[0]]
    assert last["count"] == 3 and last["next_before_id"] is None
    # a page that ends exactly at the last job has no next one
    exact = _page(cluster, alice, limit=5)
    assert len(exact["data"]) == 5 and exact["next_before_id"] is None
    # past the oldest job: an empty last page
    empty = _page(cluster, alice, before_id=min(mine))
    assert empty["data"] == [] and empty["next_before_id"] is None


@pytest.mark.parametrize("bad", ["0", "-1", "abc", "1.5", "", " ", str(MAX_ID + 1), "9" * 30])
def test_a_bad_before_id_says_what_to_send(cluster: Cluster, bad: str) -> None:
    alice = cluster.user("alice")
    response = cluster.client.get(f"{API}/jobs?before_id={bad}", headers=alice.headers)
    assert response.status_code == 422, response.text
    (error,) = response.json()["detail"]
    assert error["loc"] == ["query", "before_id"]
    assert f"a whole number from 1 to {MAX_ID}" in error["msg"], error
    assert "next_before_id" in error["msg"], error


def test_before_id_and_offset_are_not_combined(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    job_id = cluster.submit_ok(alice)
    response = cluster.client.get(
        f"{API}/jobs", params={"before_id": job_id + 1, "offset": 1}, headers=alice.headers
    )
    assert response.status_code == 422, response.text
    assert "not both" in response.json()["detail"]
    # offset 0 is no offset (a client that always sends it pages by key all the same)
    page = _page(cluster, alice, before_id=job_id + 1, offset=0)
    assert [j["id"] for j in page["data"]] == [job_id]
