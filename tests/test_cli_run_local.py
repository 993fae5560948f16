"""``trifinger-worker run-local`` as a user runs it: a subprocess, real outputs, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from policies import ZERO_TORQUE, write_policy

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.worker.job import sha256_of

CLI = Path(sys.executable).with_name("trifinger-worker")
OUTPUTS = (
    "info.json",
    "build_output.txt",
    "user_stdout.txt",
    "user_stderr.txt",
    "results.json",
    "episodes.hdf5",
    "reward.png",
    "report.json",
)


def run_cli(*args: str | Path, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    # A wide terminal, so the results table is not wrapped.
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run(
        [str(CLI), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )


@pytest.mark.parametrize(
    ("task", "episodes", "obs_size"), [("push", 2, 97), ("lift", 1, 139)], ids=["push", "lift"]
)
def test_run_local_writes_every_output(tmp_path, task, episodes, obs_size):
    policy = write_policy(tmp_path, ZERO_TORQUE, task=task)
    out = tmp_path / "out"
    result = run_cli(
        "run-local",
        policy.path,
        "--task",
        task,
        "--robot-id",
        "1",
        "--episodes",
        str(episodes),
        "--episode-length",
        "20",
        "--clock",
        "fast",
        "--out",
        out,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # The results table: title, columns, a row per episode and the mean row.
    assert f"{task} on robot 1: {episodes}/{episodes} episodes completed" in result.stdout
    for column in ("episode", "success", "transient", "mean momentary", "return", "late steps"):
        assert column in result.stdout
    assert result.stdout.count("completed") >= episodes + 1
    assert "mean ± std" in result.stdout
    assert "succeeded" in result.stdout
    assert f"outputs in {out}" in result.stdout
    for name in OUTPUTS:
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "succeeded"
    assert report["task"] == task
    assert report["episodes_completed"] == episodes
    assert report["self_test"]["passed"] is True
    assert set(report["artifacts"]) == set(OUTPUTS) - {"report.json"}
    for name, artifact in report["artifacts"].items():
        assert artifact["sha256"] == sha256_of(out / name), name
        assert artifact["size"] == (out / name).stat().st_size, name
    info = json.loads((out / "info.json").read_text())
    assert info["task"] == task and info["clock"] == "fast" and info["n_episodes"] == episodes
    assert info["repository"] == str(policy.path.resolve())
    log = read_episodes(out / "episodes.hdf5")
    assert log.n_episodes == episodes
    assert log.observations.shape == (20 * episodes, obs_size)
    assert (out / "reward.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_missing_trifinger_toml_is_a_usage_error(tmp_path):
    result = run_cli("run-local", tmp_path, "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "trifinger.toml not found" in result.stderr
    assert "[trifinger_rl_experiment]" in result.stderr
    assert not (tmp_path / "out").exists()


def test_unknown_task_is_a_usage_error(tmp_path):
    policy = write_policy(tmp_path, ZERO_TORQUE)
    result = run_cli("run-local", policy.path, "--task", "stack", "--out", tmp_path / "out")
    assert result.returncode == 2
    # the option's choices (an enum, listed in --help) refuse it before anything runs
    assert "'--task'" in result.stderr
    assert "'stack' is not one of 'push', 'lift'" in result.stderr


def test_task_without_a_policy_is_a_usage_error(tmp_path):
    policy = write_policy(tmp_path, ZERO_TORQUE, task="push")
    result = run_cli("run-local", policy.path, "--task", "lift", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "lift_policy" in result.stderr


def test_path_that_is_not_a_directory_is_a_usage_error(tmp_path):
    result = run_cli("run-local", tmp_path / "nowhere", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "is not a directory" in result.stderr


def test_bad_fault_is_a_usage_error(tmp_path):
    policy = write_policy(tmp_path, ZERO_TORQUE)
    result = run_cli("run-local", policy.path, "--fault", "melt", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "bad fault 'melt'" in result.stderr


def test_failing_policy_exits_1_with_the_reason(tmp_path):
    body = """
    class Policy(PolicyBase):
        def __init__(self, action_space, observation_space, episode_length):
            raise RuntimeError("no GPU here [/cuda] [bold]")

        def get_action(self, observation):
            return np.zeros(9)
    """
    policy = write_policy(tmp_path, body)
    out = tmp_path / "out"
    result = run_cli("run-local", policy.path, "--clock", "fast", "--out", out)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "failed" in result.stdout
    # The user's text is shown as it is (rich markup in it is not interpreted).
    assert "no GPU here [/cuda] [bold]" in result.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed"
    assert report["self_test"] is None
    assert "RuntimeError: no GPU here [/cuda] [bold]" in (out / "user_stderr.txt").read_text()


def test_an_out_folder_with_results_is_refused_unless_overwrite(tmp_path):
    """The second run into the same --out says what to do up front (it used to end in a
    raw 'File exists' of the HDF5 log and a host error); --overwrite replaces the results.
    The example policy's runs print neither gym's notice nor pybullet's banner."""
    example = Path(__file__).resolve().parents[1] / "examples" / "scripted_push"
    out = tmp_path / "out"
    (tmp_path / "out").mkdir()
    (out / "notes.txt").write_text("mine\n")
    args = ("run-local", example, "--out", out, "--episodes", "1", "--episode-length", "20")
    first = run_cli(*args, "--clock", "fast")
    assert first.returncode == 0, first.stdout + first.stderr
    for noise in ("Gym has been unmaintained", "pybullet build time"):
        assert noise not in first.stdout + first.stderr
    report = (out / "report.json").read_text()

    again = run_cli(*args, "--clock", "fast")
    assert again.returncode == 2, again.stdout + again.stderr
    message = " ".join(again.stderr.split())
    assert f"{out} already holds the results of a run" in message
    assert "--overwrite" in message and "another --out" in message
    assert "File exists" not in again.stdout + again.stderr
    assert (out / "report.json").read_text() == report  # nothing of it touched

    replaced = run_cli(*args, "--clock", "fast", "--overwrite")
    assert replaced.returncode == 0, replaced.stdout + replaced.stderr
    assert json.loads((out / "report.json").read_text())["status"] == "succeeded"
    assert (out / "notes.txt").read_text() == "mine\n"  # only the run's own files go
    assert "Gym has been unmaintained" not in replaced.stdout + replaced.stderr
