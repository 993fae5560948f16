"""``trifinger-submit collect``, ``dataset`` and ``submit --noise`` refuse a bad command
line before asking the server anything, with a message that says what to give instead
(the live commands are in ``test_collection_live.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from trifinger_cluster.client.cli import app
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise

#: nothing listens here: a command that asked the server would exit UNREACHABLE
NOWHERE = {"TRIFINGER_URL": "http://127.0.0.1:9", "TRIFINGER_TOKEN": "tfu_test"}
CREATE = ["collect", "create", "push-x", "--repo", "https://github.com/me/p@3f2a9c1"]


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config.toml"))
    monkeypatch.setenv("COLUMNS", "200")


def invoke(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, list(args), env=NOWHERE)
    return result.exit_code, " ".join(result.output.split())


def test_the_noise_is_amplitude_colon_period() -> None:
    assert ActionNoise.parse("0.2:8") == ActionNoise(std_nm=0.2, period_steps=8)
    assert str(ActionNoise.parse("0.04:4")) == "0.04:4"
    for text, says in (
        ("0.2", "AMPLITUDE:PERIOD"),
        ("0.2:x", "whole number"),
        ("0:8", "(0, 0.397]"),
        ("0.5:8", "(0, 0.397]"),
        ("0.2:0", "[1, 1500]"),
    ):
        with pytest.raises(ValueError, match=r".*") as error:
            ActionNoise.parse(text)
        assert says in str(error.value), (text, str(error.value))


@pytest.mark.parametrize("noise", ["0.2", "big:8", "0.2:8:1", "-0.1:8"])
def test_a_bad_noise_is_a_usage_error(noise: str) -> None:
    code, output = invoke(*CREATE, "--task", "push", "--episodes", "8", "--noise", noise)
    assert code == ExitCode.USAGE, output
    assert "noise" in output


def test_the_target_is_episodes_or_hours() -> None:
    for target in ([], ["--episodes", "8", "--hours", "1"]):
        code, output = invoke(*CREATE, "--task", "push", *target)
        assert code == ExitCode.USAGE, output
        assert "--episodes N or --hours H" in output


def test_the_policy_is_url_at_commit() -> None:
    code, output = invoke(
        "collect", "create", "x", "--repo", "https://github.com/me/p", "--task", "push",
        "--episodes", "8",
    )  # fmt: skip
    assert code == ExitCode.USAGE and "URL@COMMIT" in output


def test_an_evaluation_takes_no_noise_or_images() -> None:
    for option in (["--noise", "0.2:8"], ["--images"]):
        code, output = invoke(
            "submit", "--repo", "https://github.com/me/p", "--ref", "main", "--task", "push",
            "--robots", "2", *option,
        )  # fmt: skip
        assert code == ExitCode.USAGE, output
        assert "evaluation measures the policy as it is" in output


def test_dataset_build_needs_a_folder() -> None:
    code, output = invoke("dataset", "build", "push-x")
    assert code == ExitCode.USAGE and "--out" in output
