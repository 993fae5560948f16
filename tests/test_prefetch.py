"""Prefetch: the internal route naming a robot's expected next jobs (fair share, only
its own token, empty without queued jobs, not jobs claimed elsewhere), and the worker's
prefetch round that builds them into the build cache and skips a job another robot
claimed meanwhile.

On a real app and database (SQLite and PostgreSQL, see server_fixtures); the prefetch
build is real (file:// repository, sandboxed pip install)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import policy_repo, settings_for
from server_fixtures import API, Cluster, Worker

from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.robot_api import ExpectedJobs
from trifinger_cluster.policy_interface.repository_url import check_repository_url
from trifinger_cluster.worker.build import PIP_FLAGS, in_background
from trifinger_cluster.worker.build_cache import build_key
from trifinger_cluster.worker.cpu_affinity import background_cpus, shared_cpu
from trifinger_cluster.worker.fetch import resolve_commit
from trifinger_cluster.worker.prefetch import Prefetcher
from trifinger_cluster.worker.runtime import PolicyRuntime


def _next(cluster: Cluster, robot: Worker, name: str | None = None, **params: Any) -> Any:
    return cluster.client.get(
        f"{API}/internal/robots/{name or robot.name}/next", headers=robot.headers, params=params
    )


def _ids(cluster: Cluster, robot: Worker, **params: Any) -> list[int]:
    response = _next(cluster, robot, **params)
    assert response.status_code == 200, response.text
    return [job.id for job in ExpectedJobs.model_validate(response.json()).jobs]


def _busy(cluster: Cluster, robot: Worker, job_id: int) -> None:
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, "running").status_code == 204


def test_the_route_names_the_next_jobs_in_fair_share_order(cluster: Cluster) -> None:
    alice, bob = cluster.user("alice"), cluster.user("bob")
    r1 = cluster.robot("r1")
    assert _ids(cluster, r1) == []  # nothing queued: nothing expected
    first = cluster.submit_ok(alice)
    cluster.dispatch()
    _busy(cluster, r1, first)
    a2 = cluster.submit_ok(alice)
    a3 = cluster.submit_ok(alice)
    b1 = cluster.submit_ok(bob)
    # bob was never served, alice just was: bob's job first, then alice's in order
    assert _ids(cluster, r1) == [b1, a2]
    assert _ids(cluster, r1, limit=3) == [b1, a2, a3]
    assert _ids(cluster, r1, limit=1) == [b1]
    # another robot takes bob's job: it is no longer expected here
    r2 = cluster.robot("r2")
    assert [a.robot_name for a in cluster.dispatch()] == ["r2"]
    expected = _ids(cluster, r1)
    assert b1 not in expected and expected == [a2, a3]
    # read-only: asking changed nothing
    assert cluster.job_row(a2).robot_id is None
    assert r2.name == "r2"


def test_only_the_robots_own_token_may_ask(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    assert _next(cluster, r2, name=r1.name).status_code == 403
    anonymous = cluster.client.get(f"{API}/internal/robots/r1/next")
    assert anonymous.status_code == 401
    user = cluster.client.get(f"{API}/internal/robots/r1/next", headers=alice.headers)
    assert user.status_code == 401
    assert _next(cluster, r1, limit=0).status_code == 422


class _RacingClient(RobotClient):
    """The real client; right after its first answer another robot claims ``job_id``
    (the race a prefetch must lose gracefully)."""

    def __init__(self, *args: Any, race: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.race = race
        self.calls = 0

    def expected_jobs(self, robot_name: str, limit: int = 2) -> ExpectedJobs:
        answer = super().expected_jobs(robot_name, limit)
        self.calls += 1
        if self.calls == 1:
            self.race()
        return answer


@pytest.fixture
def local_cluster(make_cluster: Any) -> Cluster:
    cluster: Cluster = make_cluster(allow_local_repositories=True)
    return cluster


def test_prefetch_builds_the_expected_job_and_skips_one_claimed_elsewhere(
    local_cluster: Cluster, tmp_path: Path
) -> None:
    cluster = local_cluster
    alice, bob = cluster.user("alice"), cluster.user("bob")
    url = policy_repo(tmp_path / "src").path.as_uri()
    r1 = cluster.robot("r1")
    first = cluster.submit_ok(alice, repository=url)
    cluster.dispatch()
    _busy(cluster, r1, first)
    b1 = cluster.submit_ok(bob, repository=url, ref="main")
    a2 = cluster.submit_ok(alice, repository=url)
    r2 = cluster.robot("r2", online=False)

    def r2_claims_bobs_job() -> None:
        r2.heartbeat()
        assert [a.job_id for a in cluster.dispatch()] == [b1]
        assert r2.claim(b1).status_code == 200

    # at normal priority: at idle priority a build waits while the test machine is busy
    settings = settings_for(tmp_path / "work", prefetch_priority="normal")
    client = _RacingClient(
        "http://testserver",
        r1.token,
        transport=cluster.client._transport,
        race=r2_claims_bobs_job,
    )
    prefetcher = Prefetcher(client, settings, lambda: r1.name)
    prefetcher.kick(current_job=first)
    prefetcher.join(120)
    assert prefetcher.results == {b1: "skipped: claimed elsewhere", a2: "cached"}
    commit = resolve_commit(url, "main", settings.repository_policy())
    assert commit is not None
    cache = settings.build_cache()
    assert cache is not None
    checked = check_repository_url(url, settings.repository_policy())
    key = build_key(checked, commit, PolicyRuntime.current().identity(), PIP_FLAGS, False)
    assert cache.contains(key)
    # the prefetch's workspace is gone with it
    assert not (settings.work_dir / f"prefetch-{a2}").exists()


def test_prefetch_is_off_with_the_setting(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "work", prefetch=False)
    prefetcher = Prefetcher(RobotClient("http://127.0.0.1:9", "t"), settings, lambda: "r1")
    prefetcher.kick(current_job=1)
    assert prefetcher._thread is None


@pytest.mark.serial  # with the whole machine's CPUs, so that there is a loop CPU to keep off
def test_a_background_build_runs_at_idle_priority_off_the_loops_cpu() -> None:
    probe = "import os; print(os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)))"
    done = subprocess.run(
        [sys.executable, "-c", probe],
        preexec_fn=in_background(),
        capture_output=True,
        text=True,
        check=True,
    )
    policy, cpus = done.stdout.split(" ", 1)
    assert int(policy) == os.SCHED_IDLE
    assert cpus.strip() == str(sorted(background_cpus()))
    loop_cpu = shared_cpu()
    if loop_cpu is not None:
        assert loop_cpu not in background_cpus()
