"""A job that records the cameras' images (data collection, ``record_images``).

A short real Lift job on the fast clock, with a policy that asks for no images but moves
the fingers: the robot renders anyway, every step of the log points at the frame its
observation showed, each frame is encoded once (3 images), and the images decode to
what the cameras rendered. On the realtime clock such a job fails with a message. An
episode that breaks off keeps only the frames its steps showed.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from policies import DETERMINISTIC, write_policy

from trifinger_cluster.datasets.camera_images import N_CAMERAS, bayer_blocks, decode_image
from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.datasets.records import CameraRecording
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.spaces import ObservationCodec
from trifinger_cluster.policy_interface.tasks import LIFT, TICKS_PER_SECOND
from trifinger_cluster.worker.backend import CameraObservation, ObjectPose, RobotError
from trifinger_cluster.worker.control_loop import ENCODE_SECONDS_KEY, CameraRecorder, ClockMode
from trifinger_cluster.worker.job import (
    RECORD_IMAGES_REALTIME_MESSAGE,
    JobRunner,
    JobSpec,
    PolicyLaunch,
)
from trifinger_cluster.worker.sim_backend import SimRobot

#: The cameras run at 10 Hz, the policy at 50 Hz: a new frame every 5 steps.
STEPS_PER_FRAME = 5
EPISODE_LENGTH = 60


class RenderingRobot:
    """The real simulated robot; keeps every camera frame with images it delivered."""

    def __init__(self, robot: SimRobot) -> None:
        self._robot = robot
        self.frames: dict[float, np.ndarray] = {}

    def get_camera_observation(self, t: int) -> CameraObservation:
        observation = self._robot.get_camera_observation(t)
        if observation.images is not None:
            self.frames[observation.timestamp_s] = observation.images.copy()
        return observation

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)


def spec_of(policy_class: str, clock: ClockMode) -> JobSpec:
    return JobSpec(
        task=LIFT,
        robot_id=1,
        policy_class=policy_class,
        n_episodes=1,
        clock=clock,
        # uncharged: a frame every 5 steps exactly, however busy the machine is
        charge_policy_time=False,
        episode_length=EPISODE_LENGTH,
        warm_up_calls=0,
        post_job_checks=False,
        record_images=True,
    )


def test_a_recorded_job_logs_each_steps_camera_frame_once(tmp_path: Path) -> None:
    policy = write_policy(tmp_path, DETERMINISTIC, task="lift")
    robots: list[RenderingRobot] = []

    def factory(robot_id: int, render_cameras: bool) -> RenderingRobot:
        assert render_cameras, "a job that records images needs a robot that renders"
        robots.append(RenderingRobot(SimRobot(robot_id, render_cameras=True)))
        return robots[-1]

    runner = JobRunner(
        spec_of(policy.class_path, ClockMode.FAST),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[policy.path]),
        robot_factory=factory,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    (record,) = runner.records
    assert record.camera_images is not None
    assert record.policy_actions is None  # no noise asked for
    assert record.extra[ENCODE_SECONDS_KEY] > 0

    # the log holds what the episode recorded
    log = read_episodes(tmp_path / "out" / "episodes.hdf5", images=True)
    logged = log.camera_recording(0)
    assert isinstance(logged, CameraRecording)
    assert logged.images == record.camera_images.images
    assert np.array_equal(logged.obs_to_image, record.camera_images.obs_to_image)

    images, obs_to_image = logged.images, logged.obs_to_image
    # every step points at the start of a frame; frames follow each other, each once
    assert obs_to_image.shape == (EPISODE_LENGTH,)
    assert obs_to_image[0] == 0
    frames = sorted(set(obs_to_image.tolist()))
    assert frames == list(range(0, N_CAMERAS * len(frames), N_CAMERAS))
    assert len(images) == N_CAMERAS * len(frames)
    assert np.all(np.diff(obs_to_image) >= 0)
    # steps share a frame at the camera rate: a new one every 5 steps
    changes = [k for k in range(1, EPISODE_LENGTH) if obs_to_image[k] != obs_to_image[k - 1]]
    assert len(changes) >= EPISODE_LENGTH // STEPS_PER_FRAME - 1, changes
    assert all(b - a == STEPS_PER_FRAME for a, b in itertools.pairwise(changes)), changes

    # Each step's images are the frame its observation showed (its capture time is the
    # observation's time less its camera delay), encoded without loss of the Bayer
    # samples: the PNG decodes to exactly the mosaic of the rendered pixels.
    (robot,) = robots
    codec = ObservationCodec(LIFT)
    for k in range(EPISODE_LENGTH):
        delay = float(codec.unflatten(record.observations[k])["camera_observation"]["delay"][0])
        captured = record.t_obs[k] / TICKS_PER_SECOND - delay
        (timestamp,) = [t for t in robot.frames if abs(t - captured) < 1e-3]
        rendered = robot.frames[timestamp]
        for camera in range(N_CAMERAS):
            stored = images[obs_to_image[k] + camera]
            blocks = cv2.imdecode(np.frombuffer(stored, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(blocks, bayer_blocks(rendered[camera])), (k, camera)

    # the images decode as the datasets' loader decodes them, and show the fingers move
    decoded = [decode_image(image) for image in images]
    assert all(image.shape == (3, 270, 270) and image.dtype == np.uint8 for image in decoded)
    assert all(image.any() for image in decoded), "a black image: nothing was rendered"
    for camera in range(N_CAMERAS):
        first = decoded[camera].astype(np.int16)
        last = decoded[frames[-1] + camera].astype(np.int16)
        assert np.mean(np.abs(last - first)) > 1.0, camera
    joints = [
        codec.unflatten(record.observations[k])["robot_observation"]["position"]
        for k in (0, EPISODE_LENGTH - 1)
    ]
    assert np.max(np.abs(joints[1] - joints[0])) > 0.05, "the fingers moved"


def test_recording_images_on_the_realtime_clock_fails_with_a_clear_message(
    tmp_path: Path,
) -> None:
    policy = write_policy(tmp_path, DETERMINISTIC, task="lift")

    def factory(robot_id: int, render_cameras: bool) -> SimRobot:
        raise AssertionError("the robot must not be used")

    runner = JobRunner(
        spec_of(policy.class_path, ClockMode.REALTIME),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[policy.path]),
        robot_factory=factory,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.FAILED
    assert outcome.message == RECORD_IMAGES_REALTIME_MESSAGE
    assert "--clock fast" in outcome.message
    assert not (tmp_path / "out" / "episodes.hdf5").exists()


def camera_frame(timestamp_s: float, images: np.ndarray | None) -> CameraObservation:
    pose = ObjectPose(position=np.zeros(3), orientation=np.array([0, 0, 0, 1.0]), confidence=1)
    return CameraObservation(object_pose=pose, timestamp_s=timestamp_s, images=images)


def test_an_episode_that_broke_off_keeps_only_the_frames_its_steps_showed() -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (N_CAMERAS, 270, 270, 3), dtype=np.uint8) for _ in range(2)]
    recorder = CameraRecorder(episode_length=10)
    for step in range(6):
        # a new frame at step 5; the episode then breaks off at step 5 (5 steps done)
        recorder.record(step, camera_frame(0.1 * (step // 5), frames[step // 5]))
    broken = recorder.recording(5)
    assert len(broken.images) == N_CAMERAS
    assert broken.obs_to_image.tolist() == [0] * 5
    whole = recorder.recording(6)
    assert len(whole.images) == 2 * N_CAMERAS
    assert whole.obs_to_image.tolist() == [0] * 5 + [N_CAMERAS]
    for camera in range(N_CAMERAS):
        decoded = cv2.imdecode(np.frombuffer(whole.images[N_CAMERAS + camera], np.uint8), -1)
        assert np.array_equal(decoded, bayer_blocks(frames[1][camera]))
    assert recorder.recording(0).images == []

    # no images at all: the robot failed to render; a frame without images later keeps
    # the step on the last frame
    with pytest.raises(RobotError, match="no images"):
        CameraRecorder(3).record(0, camera_frame(0.0, None))
    recorder = CameraRecorder(3)
    recorder.record(0, camera_frame(0.0, frames[0]))
    recorder.record(1, camera_frame(0.1, None))
    assert recorder.recording(2).obs_to_image.tolist() == [0, 0]
