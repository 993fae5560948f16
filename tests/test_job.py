"""A job on one robot through ``JobRunner``: real policy processes, PyBullet, real files.

Full jobs cost a self-test (~4 s) and a cube reset per extra episode (~3 s), so most
tests run one short episode; failures before the robot is acquired cost almost nothing.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from policies import ZERO_TORQUE, PolicyDir, write_policy

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH, Task
from trifinger_cluster.worker.control_loop import ClockMode
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.job import (
    IMAGE_OBS_REALTIME_MESSAGE,
    JobOrder,
    JobOutcome,
    JobRunner,
    JobSpec,
    PolicyLaunch,
    run_job,
    sha256_of,
    sim_robot_factory,
)


class CountingFactory:
    """The real sim robot factory; remembers whether the job asked it for a robot."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, bool]] = []
        self._make = sim_robot_factory()

    def __call__(self, robot_id: int, render_cameras: bool) -> Any:
        self.calls.append((robot_id, render_cameras))
        return self._make(robot_id, render_cameras)


def run(
    policy: PolicyDir,
    out: Path,
    task: Task = PUSH,
    n_episodes: int = 1,
    episode_length: int = 20,
    factory: CountingFactory | None = None,
    **spec_kwargs: Any,
) -> JobOutcome:
    spec_kwargs.setdefault("clock", ClockMode.FAST)
    spec = JobSpec(
        task=task,
        robot_id=1,
        policy_class=policy.class_path,
        n_episodes=n_episodes,
        episode_length=episode_length,
        **spec_kwargs,
    )
    return run_job(
        spec,
        out,
        launch=PolicyLaunch(python_path=[policy.path]),
        robot_factory=factory,
    )


def read_report(out: Path) -> dict[str, Any]:
    return json.loads((out / "report.json").read_text())


def test_successful_job_writes_every_output(tmp_path):
    policy = write_policy(
        tmp_path,
        "return np.zeros(9)",
        extra="print('policy module imported', flush=True)",
    )
    out = tmp_path / "out"
    factory = CountingFactory()
    outcome = run(
        policy, out, factory=factory, info={"repository": "test/repo", "commit": "abc123"}
    )
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    assert factory.calls == [(1, False)]
    report = read_report(out)
    assert report == outcome.report
    assert report["status"] == "succeeded"
    assert report["episodes_completed"] == 1
    assert report["self_test"]["passed"] is True
    for name in (
        "info.json",
        "build_output.txt",
        "user_stdout.txt",
        "user_stderr.txt",
        "results.json",
        "episodes.hdf5",
        "reward.png",
    ):
        assert report["artifacts"][name]["sha256"] == sha256_of(out / name), name
    info = json.loads((out / "info.json").read_text())
    assert info["repository"] == "test/repo" and info["commit"] == "abc123"
    assert info["clock"] == "fast" and info["episode_length"] == 20
    assert "policy module imported" in (out / "user_stdout.txt").read_text()
    log = read_episodes(out / "episodes.hdf5")
    assert log.n_episodes == 1
    assert log.end == [EpisodeEnd.COMPLETED]
    assert log.observations.shape == (20, 97)
    assert log.timeouts[-1] and not log.timeouts[:-1].any()
    np.testing.assert_allclose(log.goal_position[0], goal_for(PUSH, 1, 0).position)
    results = json.loads((out / "results.json").read_text())
    assert results["aggregate"]["n_completed"] == 1
    # the outcome holds every fact of the job's end: nothing needs reading back
    assert outcome.commit == "abc123"
    assert outcome.aggregate == results["aggregate"]
    assert outcome.self_test == report["self_test"]
    assert {a.name: {"sha256": a.sha256, "size": a.size} for a in outcome.artifacts} == (
        report["artifacts"]
    )
    assert set(outcome.files) == {p.name for p in out.iterdir() if not p.name.startswith(".")}


def test_a_job_order_runs_only_with_a_preparation_that_names_its_policy(tmp_path):
    order = JobOrder(task=PUSH, robot_id=1, n_episodes=1)
    with pytest.raises(TypeError, match="prepare"):
        JobRunner(order, tmp_path / "out")
    spec = order.with_policy("pkg.Policy", {"commit": "abc"})
    assert spec.policy_class == "pkg.Policy" and spec.info == {"commit": "abc"}
    assert spec.task is order.task and spec.n_episodes == order.n_episodes
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.policy_class = "other.Policy"  # type: ignore[misc]


def test_invalid_action_fails_the_job_but_keeps_episodes_and_self_test(tmp_path):
    body = """
    a = np.zeros(9)
    if self.episode == 1 and self.step == 5:
        a[4] = np.nan
    return a
    """
    policy = write_policy(tmp_path, body)
    out = tmp_path / "out"
    outcome = run(policy, out, n_episodes=3)
    assert outcome.status is JobStatus.FAILED
    report = read_report(out)
    assert report["status"] == "failed"
    for fragment in ("episode 1", "step 5", "action[4]", "nan"):
        assert fragment in report["message"]
    # The robot moved, so it got its self-test; a healthy robot passes it.
    assert report["self_test"] is not None and report["self_test"]["passed"] is True
    assert report["episodes_completed"] == 1
    assert report["episodes_requested"] == 3
    log = read_episodes(out / "episodes.hdf5")
    assert log.n_episodes == 2
    assert log.end == [EpisodeEnd.COMPLETED, EpisodeEnd.INVALID_ACTION]
    assert log.n_steps.tolist() == [20, 5]
    assert "action[4]" in log.message[1]
    # Only the completed episode ends in a timeout; episode_ends splits the steps.
    assert np.flatnonzero(log.timeouts).tolist() == [19]
    assert log.episode_ends.tolist() == [19, 24]
    results = json.loads((out / "results.json").read_text())
    assert [e["end"] for e in results["episodes"]] == ["completed", "invalid_action"]


def test_get_action_raising_fails_the_job_with_the_traceback(tmp_path):
    body = "if self.step == 3:\n    raise RuntimeError('weights not found')\nreturn np.zeros(9)"
    policy = write_policy(tmp_path, body)
    out = tmp_path / "out"
    outcome = run(policy, out)
    assert outcome.status is JobStatus.FAILED
    report = read_report(out)
    assert "get_action raised RuntimeError: weights not found at step 3" in report["message"]
    assert report["self_test"] is not None
    stderr = (out / "user_stderr.txt").read_text()
    assert "Traceback (most recent call last)" in stderr
    assert "raise RuntimeError('weights not found')" in stderr
    assert report["artifacts"]["user_stderr.txt"]["sha256"] == sha256_of(out / "user_stderr.txt")
    log = read_episodes(out / "episodes.hdf5")
    assert log.end == [EpisodeEnd.POLICY_ERROR]
    assert log.n_steps.tolist() == [3]


STARTUP_FAILURES = {
    "constructor_raises": (
        """
        class Policy(PolicyBase):
            def __init__(self, action_space, observation_space, episode_length):
                raise FileNotFoundError("model.pt")

            def get_action(self, observation):
                return np.zeros(9)
        """,
        None,
        ["policy failed to start (constructor)", "constructing", "FileNotFoundError", "model.pt"],
        True,
    ),
    "module_does_not_import": (
        ZERO_TORQUE,
        "not_a_package.policies.Policy",
        ["policy failed to start (import)", "cannot import module 'not_a_package.policies'"],
        True,
    ),
    "import_raises": (
        "class Policy(PolicyBase):\n    pass\nraise ImportError('needs torch 3')",
        None,
        ["(import)", "ImportError: needs torch 3"],
        True,
    ),
    "module_without_the_class": (
        ZERO_TORQUE,
        "test_policy_pkg.policies.NoSuchPolicy",
        ["(import)", "has no class 'NoSuchPolicy'", "trifinger.toml"],
        False,
    ),
    "get_policy_config_raises": (
        """
        class Policy(PolicyBase):
            @staticmethod
            def get_policy_config():
                raise ValueError("config file missing")

            def get_action(self, observation):
                return np.zeros(9)
        """,
        None,
        ["(get_policy_config)", "get_policy_config() raised", "config file missing"],
        True,
    ),
}


@pytest.mark.parametrize("case", list(STARTUP_FAILURES))
def test_policy_that_cannot_start_fails_before_the_robot_moves(tmp_path, case):
    body, class_path, fragments, traceback = STARTUP_FAILURES[case]
    policy = write_policy(tmp_path, body)
    if class_path is not None:
        policy = PolicyDir(policy.path, class_path, policy.package_dir)
    out = tmp_path / "out"
    factory = CountingFactory()
    outcome = run(policy, out, factory=factory)
    assert outcome.status is JobStatus.FAILED
    for fragment in fragments:
        assert fragment in outcome.message
    assert factory.calls == []
    report = read_report(out)
    assert report["message"] == outcome.message
    assert report["self_test"] is None
    assert report["episodes_completed"] == 0
    assert not (out / "episodes.hdf5").exists()
    assert "user_stderr.txt" in report["artifacts"]
    if traceback:
        assert "Traceback" in (out / "user_stderr.txt").read_text()


def test_policy_that_hangs_in_its_constructor_times_out(tmp_path):
    body = """
    class Policy(PolicyBase):
        def __init__(self, action_space, observation_space, episode_length):
            time.sleep(100)

        def get_action(self, observation):
            return np.zeros(9)
    """
    policy = write_policy(tmp_path, body)
    out = tmp_path / "out"
    factory = CountingFactory()
    outcome = run(policy, out, factory=factory, startup_timeout_s=1.0)
    assert outcome.status is JobStatus.FAILED
    assert "did not answer within 1 s during startup" in outcome.message
    assert factory.calls == []
    assert read_report(out)["self_test"] is None


def test_image_policy_is_refused_on_the_realtime_clock(tmp_path):
    policy = write_policy(
        tmp_path, ZERO_TORQUE, config="PolicyConfig(flatten_obs=True, image_obs=True)"
    )
    out = tmp_path / "out"
    factory = CountingFactory()
    outcome = run(policy, out, factory=factory, clock=ClockMode.REALTIME)
    assert outcome.status is JobStatus.FAILED
    assert outcome.message == IMAGE_OBS_REALTIME_MESSAGE
    assert "fast clock" in outcome.message
    assert factory.calls == []
    report = read_report(out)
    assert report["status"] == "failed" and report["self_test"] is None


@pytest.mark.slow
def test_full_length_push_job(tmp_path):
    policy = write_policy(tmp_path, ZERO_TORQUE)
    out = tmp_path / "out"
    outcome = run(policy, out, episode_length=None, charge_policy_time=False)
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    log = read_episodes(out / "episodes.hdf5")
    assert log.n_steps.tolist() == [750]
    assert log.observations.shape == (750, 97)
    np.testing.assert_array_equal(np.diff(log.t_obs), 20)
    assert log.t_obs[-1] - log.t_obs[0] == 749 * 20
    assert not log.late.any()
    assert json.loads((out / "info.json").read_text())["episode_length"] == 750
