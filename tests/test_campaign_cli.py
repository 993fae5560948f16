"""``trifinger-submit campaign`` and ``leaderboard`` refuse a bad command line before
asking the server anything, with a message that says what to give instead (the live
commands are in ``test_campaign_live.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from trifinger_cluster.client.cli import app
from trifinger_cluster.client.cli_campaign import parse_seed
from trifinger_cluster.client.exit_codes import ExitCode

#: nothing listens here: a command that asked the server would exit UNREACHABLE
NOWHERE = {"TRIFINGER_URL": "http://127.0.0.1:9", "TRIFINGER_TOKEN": "tfu_test"}


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config.toml"))
    monkeypatch.setenv("COLUMNS", "200")


def test_a_seed_is_split_at_its_last_at_sign() -> None:
    assert parse_seed("https://github.com/me/crr@3f2a9c1") == (
        "https://github.com/me/crr",
        "3f2a9c1",
    )
    assert parse_seed("file:///home/me/crr@v1.2") == ("file:///home/me/crr", "v1.2")


@pytest.mark.parametrize(
    "seed", ["https://github.com/me/crr", "3f2a9c1", "https://github.com/me/crr@", "@3f2a9c1"]
)
def test_a_seed_without_url_and_commit_is_a_usage_error(seed: str) -> None:
    args = [
        "campaign", "create", "crr", "--task", "push", "--dataset", "real-expert",
        "--algorithm", "CRR", "--seed-repo", seed,
    ]  # fmt: skip
    result = CliRunner().invoke(app, args, env=NOWHERE)
    assert result.exit_code == ExitCode.USAGE, result.output
    assert "URL@COMMIT" in result.output


def test_create_needs_a_seed_and_a_task() -> None:
    result = CliRunner().invoke(
        app, ["campaign", "create", "crr", "--dataset", "d", "--algorithm", "A"], env=NOWHERE
    )
    assert result.exit_code == ExitCode.USAGE
    assert "--task" in result.output or "--seed-repo" in result.output


def test_a_bad_format_or_task_is_a_usage_error() -> None:
    for args in (["leaderboard", "push", "d", "--format", "pdf"], ["leaderboard", "reach"]):
        result = CliRunner().invoke(app, args, env=NOWHERE)
        assert result.exit_code == ExitCode.USAGE, result.output


def test_an_unreachable_server_is_said_so() -> None:
    result = CliRunner().invoke(app, ["leaderboard", "push", "real-expert"], env=NOWHERE)
    assert result.exit_code == ExitCode.UNREACHABLE, result.output
    assert "cannot reach the server" in result.output
