"""Camera images for policies that ask for them (``PolicyConfig(image_obs=True)``).

A job switches rendering off for its resets and self-test (a frame costs ~0.3 s in
the simulator). The first observation of an episode used to carry no images at all,
and the policy host failed its ``assert self.images is not None`` before the policy
saw anything. These tests run whole jobs, and compare the images with those of
``trifinger_rl_datasets.SimTriFingerCubeEnv(image_obs=True)`` for the same state.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pybullet
import pytest
from policies import write_policy

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.spaces import IMAGE_SHAPE
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.backend import CameraObservation
from trifinger_cluster.worker.control_loop import DEFAULT_WARM_UP_CALLS, ClockMode
from trifinger_cluster.worker.job import JobSpec, PolicyLaunch, run_job
from trifinger_cluster.worker.sim_backend import SimRobot

#: The cameras run at 10 Hz, the policy at 50 Hz: a new frame every 5 steps.
STEPS_PER_FRAME = 5

SAVE_IMAGES = """
if isinstance(observation, tuple):
    flat, images = observation
    assert isinstance(flat, np.ndarray) and flat.shape == (97,), flat.shape
else:
    images = observation["camera_observation"]["images"]
    assert set(observation) >= {"robot_observation", "camera_observation"}
assert isinstance(images, np.ndarray)
calls = getattr(self, "calls", 0)
self.calls = calls + 1
np.save(POLICY_DIR / f"call_{calls}.npy", images)
return np.zeros(9)
"""


class RecordingRobot:
    """The real simulated robot; keeps every camera observation the job asked for."""

    def __init__(self, robot: SimRobot) -> None:
        self._robot = robot
        self.camera_observations: list[CameraObservation] = []

    def get_camera_observation(self, t: int) -> CameraObservation:
        observation = self._robot.get_camera_observation(t)
        self.camera_observations.append(observation)
        return observation

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)


@pytest.mark.parametrize("flatten_obs", [True, False], ids=["flat", "dict"])
def test_a_job_with_image_observations_completes_and_logs(tmp_path: Path, flatten_obs: bool):
    policy = write_policy(
        tmp_path,
        SAVE_IMAGES,
        config=f"PolicyConfig(flatten_obs={flatten_obs}, image_obs=True)",
        warm_up=SAVE_IMAGES,
    )
    robots: list[RecordingRobot] = []

    def factory(robot_id: int, render_cameras: bool) -> RecordingRobot:
        assert render_cameras, "an image policy needs a robot that renders"
        robots.append(RecordingRobot(SimRobot(robot_id, render_cameras=True)))
        return robots[-1]

    episode_length = 30
    spec = JobSpec(
        task=PUSH,
        robot_id=1,
        policy_class=policy.class_path,
        n_episodes=1,
        clock=ClockMode.FAST,
        # uncharged: the policy's file writes must not shift its steps against the camera
        charge_policy_time=False,
        episode_length=episode_length,
    )
    outcome = run_job(
        spec,
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[policy.path]),
        robot_factory=factory,
    )
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    log = read_episodes(tmp_path / "out" / "episodes.hdf5")
    assert len(log.rewards) == episode_length

    calls = DEFAULT_WARM_UP_CALLS + episode_length
    received = [np.load(policy.package_dir / f"call_{i}.npy") for i in range(calls)]
    assert not (policy.package_dir / f"call_{calls}.npy").exists()
    for images in received:
        assert images.shape == IMAGE_SHAPE == (3, 3, 270, 270)
        assert images.dtype == np.uint8
        assert images.any(), "a black frame: nothing was rendered"

    # What the robot's cameras gave the loop, in order: the warm-up's observation, then
    # one per step and the one after the last step. The policy got exactly those pixels.
    (robot,) = robots
    with_images = [o for o in robot.camera_observations if o.images is not None]
    warm_up_frame, *episode_frames = with_images[: 1 + episode_length]
    channel_first = (0, 3, 1, 2)
    for images in received[:DEFAULT_WARM_UP_CALLS]:
        assert np.array_equal(images, np.transpose(warm_up_frame.images, channel_first))
    episode_images = received[DEFAULT_WARM_UP_CALLS:]
    for k, (images, frame) in enumerate(zip(episode_images, episode_frames, strict=True)):
        assert np.array_equal(images, np.transpose(frame.images, channel_first)), k

    # 10 Hz: a new frame every 5 steps, and the fingers' fall shows in them
    changes = [
        k
        for k in range(1, episode_length)
        if not np.array_equal(episode_images[k], episode_images[k - 1])
    ]
    assert len(changes) >= episode_length // STEPS_PER_FRAME - 1, changes
    assert all(b - a == STEPS_PER_FRAME for a, b in itertools.pairwise(changes)), changes
    timestamps = sorted({f.timestamp_s for f in episode_frames})
    assert np.allclose(np.diff(timestamps), 0.1), timestamps


#: joint positions and cube pose that no reset produces: the comparison is of a scene
#: with the fingers spread and the cube turned away from the centre
SCENE_JOINTS = [0.2, 0.7, -1.6, -0.3, 1.0, -2.1, 0.4, 0.8, -1.8]
SCENE_CUBE_POSITION = [0.04, -0.03, 0.0325]
SCENE_CUBE_ORIENTATION = [0.0, 0.0, 0.2588190451, 0.9659258263]  # 30° about z

#: The reference, in its own process (its cameras bind to PyBullet's default client).
REFERENCE_SCRIPT = """
import sys
import numpy as np
import pybullet
from trifinger_rl_datasets import SimTriFingerCubeEnv

robot_id, joints, position, orientation, out = (
    int(sys.argv[1]), eval(sys.argv[2]), eval(sys.argv[3]), eval(sys.argv[4]), sys.argv[5]
)
env = SimTriFingerCubeEnv(image_obs=True, camera_config_robot=robot_id)
env.reset()
finger = env.platform.simfinger
for index, value in zip(finger.pybullet_joint_indices, joints):
    pybullet.resetJointState(
        finger.finger_id, index, value, 0.0, physicsClientId=finger._pybullet_client_id
    )
env.platform.cube.set_state(position, orientation)
t = env.platform.get_current_timeindex()
env.platform._camera_observation_t = env.platform._get_current_camera_observation(t)
observation, _ = env._create_observation(t, np.zeros(9, dtype=np.float32))
np.save(out, observation["camera_observation"]["images"])
"""


@pytest.mark.parametrize("robot_id", [1, 5])
def test_images_are_the_references_for_the_same_state(tmp_path: Path, robot_id: int):
    reference_file = tmp_path / "reference.npy"
    subprocess.run(
        [
            sys.executable,
            "-c",
            textwrap.dedent(REFERENCE_SCRIPT),
            str(robot_id),
            json.dumps(SCENE_JOINTS),
            json.dumps(SCENE_CUBE_POSITION),
            json.dumps(SCENE_CUBE_ORIENTATION),
            str(reference_file),
        ],
        check=True,
        capture_output=True,
    )
    reference = np.load(reference_file)
    assert reference.shape == IMAGE_SHAPE

    robot = SimRobot(robot_id, render_cameras=True)
    try:
        finger = robot.platform.simfinger
        for index, value in zip(finger.pybullet_joint_indices, SCENE_JOINTS, strict=True):
            pybullet.resetJointState(
                finger.finger_id, index, value, 0.0, physicsClientId=finger._pybullet_client_id
            )
        robot.platform.cube.set_state(SCENE_CUBE_POSITION, SCENE_CUBE_ORIENTATION)
        # the frame our robot's cameras capture now, as the 10 Hz trigger would
        robot.platform._camera_observation_t = robot.platform._get_current_camera_observation(0)
        frame = robot.get_camera_observation(0)
    finally:
        robot.shutdown()
    assert frame.images is not None
    ours = np.transpose(frame.images, (0, 3, 1, 2))
    assert ours.dtype == reference.dtype == np.uint8
    assert np.array_equal(ours, reference)
