"""A small benchmark campaign on a live cluster, driven by ``trifinger-submit`` as a
researcher would: two algorithms (the bundled scripted Push policy and a zero-torque
policy) x 2 seeds x 2 robots x 2 episodes, then the leaderboard and its exports.

Real parts only: redis-server, the API under uvicorn, the dispatcher, two
``trifinger-worker serve`` processes on the simulator (fast clock, Push
episodes of 250 steps), seeds as two commits of a git repository each.

The episodes are a third of Push's 750 steps: the scripted policy has reached the cube
by then (its return was twice the zero-torque policy's when measured), and the
leaderboard's statistics do not depend on the length. Full-length Push episodes are run
in ``test_run_job`` and ``test_job``.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from live_cluster import ADMIN, Cluster, RedisServer, make_policy_repo, start_cluster
from policies import ZERO_TORQUE, scripted_push_repo
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app
from trifinger_cluster.policy_interface.tasks import STEP_SECONDS
from trifinger_cluster.worker.results import CURVE_BIN_STEPS

ROBOTS = ["sim-camp-1", "sim-camp-2"]
EPISODES_PER_TRIAL = 2
#: steps per episode: long enough for the scripted policy to push the cube
EPISODE_STEPS = 250


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.setenv("COLUMNS", "250")


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(tmp_path / "cluster", redis.url, robots=ROBOTS, users=["alice"]) as found,
    ):
        yield found


def run(cluster: Cluster, *args: str, user: str = "alice") -> Result:
    env = {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens[user]}
    return CliRunner().invoke(app, list(args), env=env, catch_exceptions=False)


def two_seed_commits(repo: Path) -> list[str]:
    """A second "training seed" as a researcher would push it: one more commit."""
    first = _git(repo, "rev-parse", "HEAD")
    (repo / "SEED").write_text("seed 1\n", encoding="utf-8")
    _git(repo, "add", "SEED")
    _git(repo, "-c", "user.name=r", "-c", "user.email=r@example.org", "commit", "-qm", "seed 1")
    return [first, _git(repo, "rev-parse", "HEAD")]


def _git(repo: Path, *args: str) -> str:
    done = subprocess.run(
        ["git", "-C", str(repo), *args], check=True, capture_output=True, text=True
    )
    return done.stdout.strip()


def create(cluster: Cluster, name: str, algorithm: str, repo: Path) -> dict[str, Any]:
    seeds = [f"file://{repo}@{commit}" for commit in two_seed_commits(repo)]
    result = run(
        cluster,
        "campaign", "create", name,
        "--task", "push", "--dataset", "sim-expert", "--algorithm", algorithm,
        "--seed-repo", seeds[0], "--seed-repo", seeds[1],
        "--robots", ",".join(ROBOTS), "--episodes", str(EPISODES_PER_TRIAL),
        "--clock", "fast", "--episode-length", str(EPISODE_STEPS), "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    campaign: dict[str, Any] = json.loads(result.stdout)
    return campaign


def test_a_small_campaign_makes_a_leaderboard_the_scripted_policy_wins(
    cluster: Cluster, tmp_path: Path
) -> None:
    scripted = scripted_push_repo(tmp_path / "scripted-push")
    zero = Path(make_policy_repo(tmp_path / "zero-torque", get_action=ZERO_TORQUE).path)
    created = [
        create(cluster, "scripted-sim", "scripted", scripted),
        create(cluster, "zero-sim", "zero-torque", zero),
    ]
    for campaign in created:
        assert campaign["progress"]["n_trials"] == 4
        assert {(t["seed"], t["robot"]) for t in campaign["trials"]} == {
            (s, r) for s in (0, 1) for r in ROBOTS
        }

    for name in ("scripted-sim", "zero-sim"):
        result = run(cluster, "campaign", "status", name, "--wait", "--timeout", "900")
        assert result.exit_code == 0, result.output
        assert "4/4 trials ended: 4 succeeded" in result.stdout

    # every trial's job ran on its own robot, with that robot's goals
    jobs: dict[int, dict[str, Any]] = {}
    for name in ("scripted-sim", "zero-sim"):
        campaign = json.loads(run(cluster, "campaign", "status", name, "--json").stdout)
        assert campaign["state"] == "finished"
        for trial in campaign["trials"]:
            job = cluster.job(trial["job_id"], user=ADMIN)
            assert job["robot"] == trial["robot"] and job["evaluation_id"] is not None
            assert job["n_episodes"] == EPISODES_PER_TRIAL
            jobs[trial["job_id"]] = job
        assert [s["commit"] for s in campaign["seeds"]] == [
            c for c in _git_log(scripted if name == "scripted-sim" else zero)
        ]

    board = json.loads(run(cluster, "leaderboard", "push", "sim-expert", "--json").stdout)
    rows = {r["algorithm"]: r for r in board["rows"]}
    assert set(rows) == {"scripted", "zero-torque"}
    for row in rows.values():
        assert row["n_seeds"] == 2 and row["n_counted"] == 4
        assert set(row["per_robot"]) == set(ROBOTS)
    # the scripted policy pushes the cube: it ranks first on return, which the cube's
    # distance to the goal at every step decides, and is never below on success. (How
    # many of its 8 episodes reach the goal, if any, differs with the CPU's BLAS kernel:
    # 1 or 2 of 8 on one robot, so success alone cannot rank it here.)
    assert rows["scripted"]["cell"]["mean"] >= rows["zero-torque"]["cell"]["mean"]
    returns = json.loads(
        run(cluster, "leaderboard", "push", "sim-expert", "--metric", "return", "--json").stdout
    )
    by_return = {r["algorithm"]: r["cell"]["mean"] for r in returns["rows"]}
    assert by_return["scripted"] > by_return["zero-torque"]
    assert returns["rows"][0]["algorithm"] == "scripted" and returns["rows"][0]["cell"]["bold"]
    # the momentary success curve: the episode's steps in bins of 0.2 s, a fraction of
    # episodes each
    curve = rows["scripted"]["momentary_success"]
    assert board["curve_bin_s"] == pytest.approx(CURVE_BIN_STEPS * STEP_SECONDS)
    assert len(curve) == math.ceil(EPISODE_STEPS / CURVE_BIN_STEPS)
    assert all(0 <= value <= 1 for value in curve)

    # each seed's value is its trials' episodes, from the jobs' own results
    for name, algorithm in (("scripted-sim", "scripted"), ("zero-sim", "zero-torque")):
        campaign = json.loads(run(cluster, "campaign", "status", name, "--json").stdout)
        for seed, value in enumerate(rows[algorithm]["cell"]["values"]):
            trials = [t for t in campaign["trials"] if t["seed"] == seed]
            successes = [jobs[t["job_id"]]["results"]["success"]["mean"] for t in trials]
            assert value == pytest.approx(sum(successes) / len(successes))

    table = run(cluster, "leaderboard", "push", "sim-expert", "--per-robot")
    assert table.exit_code == 0, table.output
    assert "scripted" in table.stdout and "ddof=1" in table.stdout
    for robot in ROBOTS:
        assert robot in table.stdout
    latex = run(cluster, "leaderboard", "push", "--format", "latex")
    assert latex.exit_code == 0, latex.output
    assert "\\toprule" in latex.stdout and "sim-expert" in latex.stdout
    assert "\\( \\mathbf{" in latex.stdout
    markdown = run(cluster, "leaderboard", "push", "sim-expert", "--format", "markdown")
    assert "| scripted |" in markdown.stdout.replace("**", "")
    results = run(cluster, "campaign", "results", "scripted-sim")
    assert results.exit_code == 0, results.output
    assert "success over seeds" in results.stdout


def _git_log(repo: Path) -> list[str]:
    """The repository's commits, oldest first."""
    return _git(repo, "rev-list", "--reverse", "HEAD").splitlines()
