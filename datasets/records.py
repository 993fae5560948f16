"""What one episode produced, step by step; the HDF5 writer and results read this.

Series share the policy-step index ``k``. Times are robot ticks (1 kHz time index ``t``)::

    t_obs[k]            observation k is taken (the policy sees it)
    t_action[k]         first tick at which action k is applied
                        (= t_obs[k] + delay + 1 when on time, later when late)
    late_ticks[k]       t_action[k] - (t_obs[k] + delay + 1), 0 when on time
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class EpisodeEnd(enum.StrEnum):
    """Why an episode stopped. Normal ends first, then failures (user, then host)."""

    COMPLETED = "completed"
    CANCELLED = "cancelled"
    #: the user's fault: bad action, policy crash, policy too slow to answer at all
    INVALID_ACTION = "invalid_action"
    POLICY_ERROR = "policy_error"
    POLICY_DIED = "policy_died"
    POLICY_TIMEOUT = "policy_timeout"
    #: ours
    ROBOT_ERROR = "robot_error"

    @property
    def is_user_failure(self) -> bool:
        return self in {
            EpisodeEnd.INVALID_ACTION,
            EpisodeEnd.POLICY_ERROR,
            EpisodeEnd.POLICY_DIED,
            EpisodeEnd.POLICY_TIMEOUT,
        }

    @property
    def is_host_failure(self) -> bool:
        return self is EpisodeEnd.ROBOT_ERROR


@dataclass
class Goal:
    position: np.ndarray  # (3,) float64
    orientation: np.ndarray  # (4,) float64, quaternion x, y, z, w


@dataclass
class CameraRecording:
    """An episode's camera images, encoded as the datasets store them
    (``camera_images.py``): every camera frame is ``n_cameras`` images in a row."""

    #: encoded images, camera frame by camera frame, cameras in order within a frame
    images: list[bytes]
    #: per policy step k: the index in ``images`` of the first camera's image of the
    #: camera frame observation k showed
    obs_to_image: np.ndarray  # (n,) int64


@dataclass
class EpisodeRecord:
    """Per-step arrays of one episode; ``n`` steps were run (``n`` may be short on failure)."""

    episode_index: int
    robot_id: int
    goal: Goal
    #: the flat observation the policy was given at step k, float32 (lossless: every
    #: leaf of the observation is float32 or a small integer)
    observations: np.ndarray  # (n, obs_size) float32
    actions: np.ndarray  # (n, 9) float64, as applied
    rewards: np.ndarray  # (n,) float64, reward of the observation after action k
    achieved: np.ndarray  # (n,) bool, goal reached at that observation
    t_obs: np.ndarray  # (n,) int64
    t_action: np.ndarray  # (n,) int64
    policy_latency_s: np.ndarray  # (n,) float64, wall time from observation sent to action back
    late_ticks: np.ndarray  # (n,) int32
    end: EpisodeEnd = EpisodeEnd.COMPLETED
    message: str = ""
    #: wall-clock duration of the episode in seconds
    duration_s: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)
    #: the policy's own actions, before the worker's action noise was added; None when
    #: the job had no noise (then they are ``actions``)
    policy_actions: np.ndarray | None = None  # (n, 9) float64
    #: recorded camera images, or None when the job did not record them
    camera_images: CameraRecording | None = None

    @property
    def n_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def late(self) -> np.ndarray:
        return self.late_ticks > 0
