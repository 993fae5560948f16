"""The robot's self-test on a real simulated robot, healthy and with injected faults."""

from __future__ import annotations

import json

import pytest
from policies import ZERO_TORQUE, write_policy

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.control_loop import ClockMode
from trifinger_cluster.worker.faults import (
    CameraDropout,
    LostTracking,
    StuckJoint,
    WeakJoint,
    parse_fault,
)
from trifinger_cluster.worker.job import JobSpec, PolicyLaunch, run_job
from trifinger_cluster.worker.self_test import POSE_TICKS, REACHABLE_POSES, run_self_test
from trifinger_cluster.worker.sim_backend import SimRobot

EXPECTED_CHECKS = {
    "robot_driver",
    *(f"reach_pose_{i}" for i in range(4)),
    *(f"tip_force_free_pose_{i}" for i in range(4)),
    *(f"end_stop_{i}" for i in range(2)),
    *(f"tip_force_contact_{i}" for i in range(2)),
    "tracking_confidence",
    "cube_on_ground",
    "camera_frame_age",
}


def test_healthy_robot_passes(make_robot):
    robot, _ = make_robot()
    report = run_self_test(robot)
    assert report.passed, report.summary()
    assert {c.name for c in report.checks} == EXPECTED_CHECKS
    assert report.failed_checks == []
    assert report.summary() == f"self-test passed ({len(EXPECTED_CHECKS)} checks)"
    document = report.to_dict()
    assert json.loads(json.dumps(document)) == document
    # Every check keeps value and threshold, on the right side of its bound.
    for check in report.checks:
        if check.bound == "max":
            assert check.value <= check.threshold, check
        else:
            assert check.bound == "min" and check.value >= check.threshold, check
    # How long it took, and each part of it; a healthy robot rests long before
    # POSE_TICKS, so its poses are held shorter.
    assert [p["name"] for p in document["parts"]] == PARTS
    assert document["duration_s"] == pytest.approx(
        sum(p["duration_s"] for p in document["parts"]), abs=0.01
    )
    assert all(p["duration_s"] > 0 for p in document["parts"])
    for part in document["parts"][: len(REACHABLE_POSES)]:
        assert 0 < part["ticks"] < POSE_TICKS, part


PARTS = [
    *(f"reach_pose_{i}" for i in range(4)),
    "end_stop_0",
    "end_stop_1",
    "safe_pose",
    "object_tracking",
]


#: fault -> (prefix every failed check must have, a check that must fail)
FAULTS = {
    "weak_joint": (WeakJoint(1, 0.1), ("reach_pose_", "tip_force_"), "reach_pose_"),
    "stuck_joint": (StuckJoint(4), ("reach_pose_", "tip_force_"), "reach_pose_"),
    "camera_dropout": (CameraDropout(), ("camera_frame_age",), "camera_frame_age"),
    "lost_tracking": (LostTracking(), ("tracking_confidence",), "tracking_confidence"),
}


@pytest.mark.parametrize("case", list(FAULTS))
def test_each_fault_fails_the_check_that_watches_it(make_robot, case):
    fault, allowed, expected = FAULTS[case]
    robot, _ = make_robot()
    robot.inject_fault(fault)
    report = run_self_test(robot)
    assert not report.passed
    failed = [c.name for c in report.failed_checks]
    assert any(name.startswith(expected) for name in failed), failed
    assert all(name.startswith(allowed) for name in failed), failed
    summary = report.summary()
    assert summary.startswith("self-test failed: ")
    for name in failed:
        assert name in summary
    assert report.to_dict()["passed"] is False
    if case == "weak_joint":
        # a joint that cannot get there keeps moving: held the full time, as always
        reach = [p for p in report.parts if p.name.startswith("reach_pose_")]
        assert [p.ticks for p in reach] == [POSE_TICKS] * len(REACHABLE_POSES)


def test_clearing_faults_heals_the_robot(make_robot):
    robot, _ = make_robot()
    robot.inject_fault(LostTracking())
    robot.clear_faults()
    t = robot.get_current_timeindex()
    assert robot.get_camera_observation(t).object_pose.confidence == 1.0


def test_faults_on_joints_that_do_not_exist_are_refused():
    robot = SimRobot(1)
    try:
        with pytest.raises(ValueError, match="joint 9 does not exist"):
            robot.inject_fault(StuckJoint(9))
        with pytest.raises(ValueError, match=r"joints are 0\.\.8"):
            robot.inject_fault(WeakJoint(-1))
    finally:
        robot.shutdown()


@pytest.mark.parametrize(
    ("text", "fault"),
    [
        ("weak_joint:3", WeakJoint(3, 0.1)),
        ("weak_joint:3:0.5", WeakJoint(3, 0.5)),
        ("stuck_joint:4", StuckJoint(4)),
        ("camera_dropout", CameraDropout()),
        (" lost_tracking ", LostTracking()),
    ],
)
def test_parse_fault(text, fault):
    assert parse_fault(text) == fault


@pytest.mark.parametrize("text", ["weak_joint", "stuck_joint:x", "camera_dropout:1", "melt"])
def test_parse_fault_rejects_garbage_with_the_syntax(text):
    with pytest.raises(ValueError, match="stuck_joint:J"):
        parse_fault(text)


def test_job_on_a_faulty_robot_is_a_host_error_naming_the_check(tmp_path):
    policy = write_policy(tmp_path, ZERO_TORQUE)
    out = tmp_path / "out"
    spec = JobSpec(
        task=PUSH,
        robot_id=1,
        policy_class=policy.class_path,
        n_episodes=1,
        clock=ClockMode.FAST,
        episode_length=10,
        faults=[LostTracking()],
    )
    outcome = run_job(spec, out, launch=PolicyLaunch(python_path=[policy.path]))
    assert outcome.status is JobStatus.HOST_ERROR
    assert "tracking_confidence" in outcome.message
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "host_error"
    assert "tracking_confidence" in report["message"]
    assert report["self_test"]["passed"] is False
    failed = [c["name"] for c in report["self_test"]["checks"] if not c["passed"]]
    assert failed == ["tracking_confidence"]
    assert [p["name"] for p in report["self_test"]["parts"]] == PARTS
    assert report["self_test"]["duration_s"] > 0
    # The user's episode itself ran to the end and is kept.
    assert report["episodes_completed"] == 1
    info = json.loads((out / "info.json").read_text())
    assert info["faults"] == ["LostTracking()"]
