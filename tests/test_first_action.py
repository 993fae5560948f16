"""The first action of an episode, as on the real robot: awaited, not timed.

``robot_interfaces`` holds the robot until the first action arrives (within a
first-action timeout); the episode's clock starts then. A model that compiles on its
first call (TorchScript takes ~0.3 s, 90 ms and 20 ms on its first three) must not
make an episode's first steps late: the loop waits for step 0, and the job warms the
policy up on the first observation before the first episode.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from policies import PolicyDir, write_policy

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH, TICKS_PER_STEP
from trifinger_cluster.worker.control_loop import (
    DEFAULT_WARM_UP_CALLS,
    ClockMode,
    ControlLoop,
    FastClock,
    RealtimeClock,
)
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.job import JobOutcome, JobSpec, PolicyLaunch, run_job
from trifinger_cluster.worker.pacing import PacedRobot

#: how long an episode whose policy never answers its first call (it sleeps an hour) may
#: take to end at its 1.5 s first-action timeout here: a wide margin for a loaded
#: machine, far below the hang; the property is that the timeout acts, not how fast
FIRST_ACTION_TIMED_OUT_WITHIN_S = 20.0

#: sleeps 2 s on the first call of every episode, then answers at once
SLOW_FIRST_CALL = """
if self.step == 0:
    time.sleep(2.0)
return np.full(9, 0.05)
"""

#: never answers its first call
HANGS_ON_FIRST_CALL = """
if self.step == 0:
    time.sleep(3600)
return np.zeros(9)
"""

#: like a TorchScript model: slow first calls of the process, fast afterwards; it
#: records the order of the calls it gets
JIT_LIKE = """
class Policy(PolicyBase):
    COMPILE_S = (0.3, 0.09, 0.025)

    def __init__(self, action_space, observation_space, episode_length):
        self.calls = 0
        self.order = []

    @staticmethod
    def get_policy_config():
        return PolicyConfig()

    def reset(self):
        self.order.append("reset")
        (POLICY_DIR / "order.json").write_text(json.dumps(self.order))

    def get_action(self, observation):
        if self.calls < len(self.COMPILE_S):
            time.sleep(self.COMPILE_S[self.calls])
        self.calls += 1
        self.order.append("get_action")
        (POLICY_DIR / "order.json").write_text(json.dumps(self.order))
        return np.zeros(9)
"""


def run_charged_job(policy: PolicyDir, tmp_path: Path, **spec: Any) -> JobOutcome:
    """A fast-clock job that charges the policy's compute time; it must succeed."""
    spec.setdefault("robot_id", 1)
    outcome = run_job(
        JobSpec(
            task=PUSH,
            policy_class=policy.class_path,
            clock=ClockMode.FAST,
            charge_policy_time=True,
            **spec,
        ),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[policy.path]),
    )
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    return outcome


def _late_when_charged(latency_s: np.ndarray) -> np.ndarray:
    """The fast clock's lateness for these compute times (ticks past the Push delay)."""
    charged = np.ceil(np.asarray(latency_s) * 1000).astype(int)
    return np.maximum(charged - PUSH.obs_action_delay, 0)


#: the realtime clock's lateness is real time: measured alone on the machine
REALTIME_ALONE = pytest.param("realtime", marks=pytest.mark.serial)


@pytest.mark.parametrize("clock", ["fast", REALTIME_ALONE])
def test_a_slow_first_action_is_not_late(tmp_path, make_robot, run_episodes, clock):
    policy = write_policy(tmp_path, SLOW_FIRST_CALL)
    robot, holding = make_robot()
    (record,) = run_episodes(
        policy,
        episode_length=15,
        clock=clock,
        charge_policy_time=True,
        robot=robot,
        holding=holding,
    )
    assert record.end is EpisodeEnd.COMPLETED, record.message
    assert record.policy_latency_s[0] >= 2.0
    assert record.late_ticks[0] == 0
    if clock == "fast":
        # later steps are charged what they took: late only where the machine made a
        # fast policy slower than its budget (other processes share these CPUs)
        np.testing.assert_array_equal(
            record.late_ticks[1:], _late_when_charged(record.policy_latency_s[1:])
        )
    else:
        assert np.median(record.late_ticks[1:]) == 0, record.late_ticks
    # step 0 is on time by definition: a(0) acts d + 1 ticks after the episode's start
    assert record.t_action[0] - record.t_obs[0] == PUSH.obs_action_delay + 1
    assert record.t_obs[1] - record.t_obs[0] == TICKS_PER_STEP


def test_every_episode_of_a_job_waits_for_its_first_action(tmp_path: Path):
    policy = write_policy(tmp_path, SLOW_FIRST_CALL)
    run_charged_job(policy, tmp_path, robot_id=2, n_episodes=2, episode_length=20)
    log = read_episodes(tmp_path / "out" / "episodes.hdf5")
    latency = np.asarray(log.policy_latency_s)
    late = np.asarray(log.late_ticks)
    first_steps = np.flatnonzero(latency >= 2.0)
    assert first_steps.tolist() == [0, 20], "each episode's step 0 slept"
    assert late[first_steps].tolist() == [0, 0]
    others = np.setdiff1d(np.arange(len(late)), first_steps)
    np.testing.assert_array_equal(late[others], _late_when_charged(latency[others]))


@pytest.mark.parametrize("clock", ["fast", "realtime"])
def test_a_policy_that_never_gives_its_first_action_times_out(
    tmp_path, make_robot, start_policy, clock
):
    policy = write_policy(tmp_path, HANGS_ON_FIRST_CALL)
    # a short step timeout proves the first action has its own, longer one
    process = start_policy(policy, step_timeout_s=0.2, first_action_timeout_s=1.5)
    robot, holding = make_robot()
    if clock == "fast":
        loop = ControlLoop(PUSH, robot, process, FastClock(True), 10)
    else:
        paced = PacedRobot(robot)
        loop = ControlLoop(PUSH, paced, process, RealtimeClock(paced), 10)
    process.reset(0)
    record = loop.run_episode(0, goal_for(PUSH, 1, 0), holding)
    assert record.end is EpisodeEnd.POLICY_TIMEOUT
    assert "1.5 s" in record.message and "first action" in record.message, record.message
    assert 1.4 <= record.duration_s < FIRST_ACTION_TIMED_OUT_WITHIN_S
    assert len(record.rewards) == 0


def test_the_job_warms_a_jit_policy_up_before_its_first_episode(tmp_path: Path):
    policy = write_policy(tmp_path, JIT_LIKE)
    outcome = run_charged_job(policy, tmp_path, n_episodes=1, episode_length=20)
    log = read_episodes(tmp_path / "out" / "episodes.hdf5")
    latency = np.asarray(log.policy_latency_s)
    late = np.asarray(log.late_ticks)
    assert late[0] == 0
    np.testing.assert_array_equal(late[1:], _late_when_charged(latency[1:]))
    warm_up_ms = outcome.report["warm_up_ms"]
    assert len(warm_up_ms) == DEFAULT_WARM_UP_CALLS
    # the compiling calls were all in the warm-up
    assert warm_up_ms[0] >= 300 and warm_up_ms[1] >= 90 and warm_up_ms[2] >= 25
    # the warm-up is outside every episode: before the first reset()
    order = json.loads((policy.package_dir / "order.json").read_text())
    assert order == ["get_action"] * DEFAULT_WARM_UP_CALLS + ["reset"] + ["get_action"] * 20


def test_without_the_warm_up_the_jit_policys_second_call_is_late(tmp_path: Path):
    """The reason for the warm-up: step 0 is awaited, but step 1 is timed."""
    policy = write_policy(tmp_path, JIT_LIKE)
    outcome = run_charged_job(
        policy, tmp_path, robot_id=1, n_episodes=1, episode_length=10, warm_up_calls=0
    )
    late = np.asarray(read_episodes(tmp_path / "out" / "episodes.hdf5").late_ticks)
    assert late[0] == 0 and late[1] >= 80 and late[2] >= 15
    assert outcome.report["warm_up_ms"] == []
