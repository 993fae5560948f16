"""The interface a policy implements; the same as ``trifinger_rl_datasets.PolicyBase``.

A policy written against ``trifinger_rl_datasets.PolicyBase`` runs unchanged: the
cluster only relies on the constructor signature, ``get_policy_config()``, ``reset()``
and ``get_action()``, which both classes share.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

ObservationType = np.ndarray | dict[str, Any] | tuple[np.ndarray, np.ndarray]


@dataclass
class PolicyConfig:
    """What kind of observations the policy expects.

    Args:
        flatten_obs: flat float64 vector (True) or nested dict (False).
        image_obs: include the three camera images (3, 3, 270, 270) uint8, refreshed at
            10 Hz. With ``flatten_obs`` the observation is the tuple
            ``(flat_vector, images)``; otherwise the images sit in
            ``observation["camera_observation"]["images"]``.
    """

    flatten_obs: bool = True
    image_obs: bool = False


class PolicyBase(abc.ABC):
    """Base class of a TriFinger policy."""

    def __init__(
        self, action_space: gym.Space[Any], observation_space: gym.Space[Any], episode_length: int
    ) -> None:
        return None

    @staticmethod
    def get_policy_config() -> PolicyConfig:
        return PolicyConfig()

    def reset(self) -> None:  # noqa: B027 - optional to override
        """Called at the beginning of each episode."""

    @abc.abstractmethod
    def get_action(self, observation: ObservationType) -> np.ndarray:
        """Return the 9 joint torques to apply, each within ±0.397 Nm."""
