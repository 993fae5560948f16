"""The operator commands of ``trifinger-cluster`` (robots, alerts) against a live API:
they find the server and the token as ``trifinger-submit`` does (options, environment,
``login``'s file) and exit with the one table of ``client/exit_codes.py``."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from live_cluster import Cluster, RedisServer, start_cluster
from served_app import free_port
from typer.testing import CliRunner, Result

from trifinger_cluster.client.config import save_config
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.server.cli import app
from trifinger_cluster.server.models import Role

ROBOT = "sim-op-1"


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.delenv("TRIFINGER_URL", raising=False)
    monkeypatch.delenv("TRIFINGER_TOKEN", raising=False)
    monkeypatch.setenv("COLUMNS", "200")


@pytest.fixture(scope="module")
def idle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    """A cluster whose robot has no worker; an operator olga and a researcher alice."""
    folder = tmp_path_factory.mktemp("operator-cli")
    with (
        RedisServer(folder / "redis") as redis,
        start_cluster(
            folder / "cluster",
            redis.url,
            robots=[ROBOT],
            users=["alice", ("olga", Role.OPERATOR)],
            start_workers=False,
        ) as cluster,
    ):
        yield cluster


def run(args: list[str], env: dict[str, str] | None = None) -> Result:
    return CliRunner().invoke(app, args, env=env, catch_exceptions=False)


def as_user(cluster: Cluster, name: str = "olga") -> dict[str, str]:
    return {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens[name]}


def test_robots_list_finds_the_server_as_trifinger_submit_does(idle: Cluster) -> None:
    listed = run(["robots", "list", "--json"], as_user(idle))
    assert listed.exit_code == 0, listed.output
    assert [r["name"] for r in json.loads(listed.stdout)["data"]] == [ROBOT]
    # no option, no environment: the file `trifinger-submit login` writes
    save_config(idle.base_url, idle.user_tokens["olga"])
    from_login = run(["robots", "list"])
    assert from_login.exit_code == 0, from_login.output
    assert ROBOT in from_login.stdout
    # --url and --token win over the file
    alice = ["--url", idle.base_url, "--token", idle.user_tokens["alice"]]
    assert run(["robots", "list", *alice]).exit_code == ExitCode.AUTH


def test_each_failure_has_its_own_exit_code(idle: Cluster) -> None:
    researcher = run(["robots", "list"], as_user(idle, "alice"))
    assert researcher.exit_code == ExitCode.AUTH and "not allowed" in researcher.stderr
    bad = run(["alerts", "list"], {**as_user(idle), "TRIFINGER_TOKEN": "tfr_not_a_token"})
    assert bad.exit_code == ExitCode.AUTH and "trifinger-submit login" in bad.stderr
    unknown = run(["robots", "drain", "no-such-robot", "--json"], as_user(idle))
    assert unknown.exit_code == ExitCode.REFUSED
    assert json.loads(unknown.stdout)["error"]["status"] == 404
    gone = run(["robots", "list", "--url", f"http://127.0.0.1:{free_port()}", "--token", "t"])
    assert gone.exit_code == ExitCode.UNREACHABLE and "cannot reach the server" in gone.stderr
    no_url = run(["robots", "list"])
    assert no_url.exit_code == ExitCode.USAGE and "trifinger-submit login" in no_url.stderr
    neither = run(["robots", "inject-fault", ROBOT], as_user(idle))
    assert neither.exit_code == ExitCode.USAGE


def test_drain_then_resume_and_alerts(idle: Cluster) -> None:
    drained = run(["robots", "drain", ROBOT, "--reason", "camera swap"], as_user(idle))
    assert drained.exit_code == 0, drained.output
    fleet = json.loads(run(["robots", "list", "--json"], as_user(idle)).stdout)["data"]
    assert fleet[0]["state"] == "draining" and fleet[0]["state_reason"] == "camera swap"
    resumed = run(["robots", "resume", ROBOT, "--json"], as_user(idle))
    assert resumed.exit_code == 0, resumed.output
    fleet = json.loads(run(["robots", "list", "--json"], as_user(idle)).stdout)["data"]
    assert fleet[0]["state"] != "draining"
    alerts = run(["alerts", "list", "--all", "--json"], as_user(idle))
    assert alerts.exit_code == 0 and "data" in json.loads(alerts.stdout)
    assert "alerts" in run(["alerts", "list"], as_user(idle)).stdout
    history = run(["robots", "self-tests", ROBOT, "--json"], as_user(idle))
    assert history.exit_code == 0 and json.loads(history.stdout)["robot"] == ROBOT
    assert run(["robots", "self-tests", ROBOT], as_user(idle)).exit_code == 0
    assert run(["alerts", "ack", "999999"], as_user(idle)).exit_code == ExitCode.REFUSED


def test_version_completion_and_help() -> None:
    version = run(["--version"])
    assert version.exit_code == 0 and version.stdout.startswith("trifinger-cluster ")
    top = run(["--help"]).stdout
    assert "--install-completion" in top and "Exit codes:" in top
    for command in (["robots", "drain"], ["alerts", "ack"], ["users", "add"], ["up"]):
        shown = run([*command, "--help"]).stdout
        assert "Examples:" in shown and f"trifinger-cluster {' '.join(command)}" in shown
        assert "6  no token" in shown
