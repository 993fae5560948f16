"""``trifinger-submit submit --robots K`` against a live cluster (real server under uvicorn,
real dispatcher thread, real Redis; ``live_cluster``) whose robots have no worker: they
never sent a heartbeat, so they are offline (out of service) and every evaluation job
waits for its robot.

- ``--wait`` says what the jobs wait for, and ends when the dispatcher gives up on them
  (the trials are missing) instead of hanging;
- ``--timeout`` bounds the whole command, not each watched job;
- status, results and the evaluation table say what waits, and what the aggregate is over;
- ``--episodes`` is refused for an evaluation, and ``--help`` says so.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from live_cluster import Cluster, RedisServer, make_policy_repo, start_cluster, wait_for
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app

ROBOTS = ["sim-a", "sim-b"]
#: how long the first cluster's evaluations wait for a robot
SHORT_WAIT_S = 3.0
#: ``--timeout`` of a watch of two jobs, and when the first of them is cancelled (well
#: before the timeout, however late the cancel comes on a loaded machine): a timeout per
#: watched job would end the command at CANCEL_AFTER_S + TIMEOUT_S, the bound of the
#: whole command ends it at TIMEOUT_S
TIMEOUT_S = 20.0
CANCEL_AFTER_S = 11.0
#: how late after TIMEOUT_S the command may end here: a wide margin for a loaded machine
#: (the property is which bound acts, not how fast), still below CANCEL_AFTER_S
LATE_S = 10.0


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.setenv("COLUMNS", "250")


@pytest.fixture
def short_wait(tmp_path: Path) -> Iterator[Cluster]:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(
            tmp_path / "cluster",
            redis.url,
            robots=ROBOTS,
            start_workers=False,
            evaluation_robot_wait_s=SHORT_WAIT_S,
        ) as cluster,
    ):
        yield cluster


@pytest.fixture
def long_wait(tmp_path: Path) -> Iterator[Cluster]:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(tmp_path / "cluster", redis.url, robots=ROBOTS, start_workers=False) as c,
    ):
        yield c


def run(cluster: Cluster, args: list[str]) -> Result:
    env = {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens["alice"]}
    return CliRunner().invoke(app, args, env=env, catch_exceptions=False)


def evaluation_args(tmp_path: Path, *more: str) -> list[str]:
    repo = make_policy_repo(tmp_path / "policy")
    return ["submit", "--repo", repo.url, "--ref", "main", "--task", "push", *more]


def test_wait_says_what_it_waits_for_and_ends_with_the_trials_missing(
    short_wait: Cluster, tmp_path: Path
) -> None:
    started = time.monotonic()
    args = evaluation_args(tmp_path, "--robots", "2", "--clock", "fast", "--wait")
    result = run(short_wait, [*args, "--timeout", "60"])
    elapsed = time.monotonic() - started
    out = result.stdout
    assert result.exit_code == 4, result.output  # its jobs were cancelled
    assert elapsed < 30, f"took {elapsed:.0f} s"
    # the first job's watch says what it waits for (both give up at the same moment, so
    # the second has ended by the time its watch starts)
    assert "waiting for sim-a, out of service (offline) since" in out
    for robot in ROBOTS:
        assert f"{robot} stayed out of service" in out
    assert "counts this trial as missing" in out
    assert "over 0 of 2 robots; 0 failed, 2 missing (sim-a, sim-b)" in out
    assert "has not ended" not in result.stderr


def test_timeout_bounds_the_whole_command_and_the_waits_are_shown(
    long_wait: Cluster, tmp_path: Path
) -> None:
    alice = long_wait.client("alice")

    def cancel_the_first_job_later() -> None:
        jobs = wait_for(
            lambda: alice.get("/api/v1/jobs").json()["data"], 20, "the evaluation's jobs"
        )
        time.sleep(max(0.0, started + CANCEL_AFTER_S - time.monotonic()))
        alice.post(f"/api/v1/jobs/{min(j['id'] for j in jobs)}/cancel")

    canceller = threading.Thread(target=cancel_the_first_job_later, daemon=True)
    args = evaluation_args(tmp_path, "--robots", "2", "--wait", "--timeout", f"{TIMEOUT_S:g}")
    started = time.monotonic()
    canceller.start()
    result = run(long_wait, args)
    elapsed = time.monotonic() - started
    canceller.join(10)
    # the first job ended after CANCEL_AFTER_S: the second gets what is left of
    # TIMEOUT_S, not TIMEOUT_S more
    assert result.exit_code == 4, result.output
    assert f"has not ended after {TIMEOUT_S:g} s" in result.stderr
    assert elapsed < TIMEOUT_S + LATE_S < CANCEL_AFTER_S + TIMEOUT_S, f"took {elapsed:.1f} s"
    # the table printed on the way out: where each trial stands
    assert "waiting for sim-b, out of service (offline)" in result.stdout
    assert "over 0 of 2 robots; 0 failed, 1 cancelled (sim-a), 0 missing" in result.stdout

    evaluation_id = alice.get("/api/v1/jobs").json()["data"][0]["evaluation_id"]
    waiting = max(j["id"] for j in alice.get("/api/v1/jobs").json()["data"])
    status = run(long_wait, ["status", str(waiting)])
    assert status.exit_code == 0
    assert "waiting for sim-b, out of service (offline) since" in status.stdout
    assert "runs on sim-b" in status.stdout
    listing = run(long_wait, ["list"])
    assert "waiting for sim-b" in listing.stdout
    results = run(long_wait, ["results", f"e{evaluation_id}"])
    assert "waiting" in results.stdout and "cancelled by alice" in results.stdout


def test_episodes_are_refused_for_an_evaluation_and_help_says_so(tmp_path: Path) -> None:
    # refused before anything is sent: no server needed
    refused = CliRunner().invoke(app, evaluation_args(tmp_path, "--robots", "2", "--episodes", "3"))
    assert refused.exit_code == 2
    assert "each robot's fixed goals" in refused.output
    help_text = CliRunner().invoke(app, ["submit", "--help"]).stdout
    assert "Not with --robots" in help_text
