"""TorchScript MLP policies for the TriFinger Push and Lift tasks.

The networks are shipped inside the package (``models/*.pt``, built by
``make_models.py``) and loaded with :mod:`importlib.resources`, so the policy works
wherever the package is installed, without network or a path into the repository.
"""

from __future__ import annotations

import importlib.resources
import io
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from trifinger_rl_datasets import PolicyBase, PolicyConfig

N_JOINTS = 9


def load_model(filename: str) -> torch.jit.ScriptModule:
    """Load a TorchScript module shipped as package data, on the CPU."""
    resource = importlib.resources.files(__package__).joinpath("models", filename)
    # Read bytes rather than asking for a file path: works for zipped installs too.
    buffer = io.BytesIO(resource.read_bytes())
    model = torch.jit.load(buffer, map_location="cpu")
    model.eval()
    return model


class TorchScriptPolicyBase(PolicyBase):
    """Runs a TorchScript MLP on the flat observation; subclasses name the model."""

    model_file: ClassVar[str]
    obs_dim: ClassVar[int]

    def __init__(
        self,
        action_space: gym.Space,
        observation_space: gym.Space,
        episode_length: int,
    ) -> None:
        super().__init__(action_space, observation_space, episode_length)
        # The robot's policy process has a tight budget (10 ms Push, 2 ms Lift) and
        # shares the machine with the control loop: a single thread avoids the cost of
        # waking a thread pool for a matrix this small and leaves the other cores alone.
        torch.set_num_threads(1)
        shape = getattr(observation_space, "shape", None)
        if shape is not None and tuple(shape) != (self.obs_dim,):
            raise ValueError(
                f"{type(self).__name__} expects a flat observation of {self.obs_dim}"
                f" values, the environment gives shape {shape}"
            )
        self.model = load_model(self.model_file)
        # Reused input buffer: saves an allocation per step.
        self._input = torch.zeros((1, self.obs_dim), dtype=torch.float32)
        # TorchScript optimises the graph during the first calls; do them now so the
        # first real steps of an episode are not late.
        with torch.no_grad():
            for _ in range(5):
                self.model(self._input)

    @staticmethod
    def get_policy_config() -> PolicyConfig:
        return PolicyConfig(flatten_obs=True, image_obs=False)

    def reset(self) -> None:
        # An MLP has no state between steps.
        pass

    def get_action(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation)
        if obs.shape != (self.obs_dim,):
            raise ValueError(
                f"expected a flat observation of shape ({self.obs_dim},), got {obs.shape}"
            )
        # copy_ converts float64 to float32 in place, in the buffer the model reads.
        self._input[0].copy_(torch.from_numpy(obs))
        with torch.no_grad():
            torques = self.model(self._input)[0]
        # No clipping: the network ends in tanh scaled by the torque limit, so every
        # output is already within +-0.397 Nm; clipping here would hide a broken model.
        return torques.numpy().astype(np.float32, copy=True)


class TorchScriptPushPolicy(TorchScriptPolicyBase):
    """MLP policy for the Push task (flat observation of 97 values)."""

    model_file = "push_mlp.pt"
    obs_dim = 97


class TorchScriptLiftPolicy(TorchScriptPolicyBase):
    """MLP policy for the Lift task (flat observation of 139 values)."""

    model_file = "lift_mlp.pt"
    obs_dim = 139
