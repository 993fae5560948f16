"""Build the example TorchScript MLPs shipped in ``trifinger_mlp_example/models/``.

Run from this folder (needs torch and trifinger_rl_datasets, not needed at run time):

    python make_models.py

The networks are untrained: they stand in for a policy you trained yourself (e.g. with
offline RL on the TriFinger datasets). What matters for the example is the interface:
a flat float32 observation of 97 (Push) or 139 (Lift) values in, 9 joint torques out.
Seeds are fixed so that running this script again rebuilds the same weights.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from trifinger_rl_datasets import SimTriFingerCubeEnv

#: Reference environment settings per task (difficulty 1 is Push, 4 is Lift).
TASKS: dict[str, int] = {"push": 1, "lift": 4}
HIDDEN = 256
#: Scale of the last layer's weights: keeps tanh far from saturation so the untrained
#: network commands only small torques and the fingers move gently.
OUTPUT_WEIGHT_SCALE = 0.02
#: Largest float32 not above 0.397 Nm. float32(0.397) is 0.39700001..., which a check in
#: float64 against 0.397 would refuse; scaling by this value keeps |tanh| <= 1 in range.
TORQUE_SCALE = float(np.nextafter(np.float32(0.397), np.float32(0.0)))
MODELS_DIR = Path(__file__).resolve().parent / "trifinger_mlp_example" / "models"


class MLPPolicyNet(nn.Module):
    """Observation normalisation, 2 hidden layers and a tanh torque head."""

    def __init__(self, low: np.ndarray, high: np.ndarray, hidden: int = HIDDEN) -> None:
        super().__init__()
        n_in = low.shape[0]
        centre = (high + low) / 2.0
        # Constant entries (zero range) would divide by zero: leave them unscaled.
        half_range = np.where(high > low, (high - low) / 2.0, 1.0)
        # Buffers, not parameters: the normalisation is part of the saved model, so the
        # policy can feed raw observations and cannot get the statistics wrong.
        self.register_buffer("obs_centre", torch.as_tensor(centre, dtype=torch.float32))
        self.register_buffer("obs_half_range", torch.as_tensor(half_range, dtype=torch.float32))
        self.body = nn.Sequential(
            nn.Linear(n_in, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
        )
        self.head = nn.Linear(hidden, 9)
        with torch.no_grad():
            self.head.weight.mul_(OUTPUT_WEIGHT_SCALE)
            self.head.bias.zero_()
        self.torque_scale = TORQUE_SCALE

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs - self.obs_centre) / self.obs_half_range
        return torch.tanh(self.head(self.body(x))) * self.torque_scale


def observation_bounds(difficulty: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the flat observation, in the same order as ``gym.spaces.flatten``."""
    env = SimTriFingerCubeEnv(difficulty=difficulty, keypoint_obs=True)
    flat = gym.spaces.flatten_space(env.observation_space)
    assert isinstance(flat, gym.spaces.Box)
    return flat.low.astype(np.float64), flat.high.astype(np.float64)


def build(task: str, seed: int) -> Path:
    torch.manual_seed(seed)
    low, high = observation_bounds(TASKS[task])
    net = MLPPolicyNet(low, high).eval()
    # Freezing inlines the weights into the graph: a smaller, faster module for inference.
    scripted = torch.jit.freeze(torch.jit.script(net))
    path = MODELS_DIR / f"{task}_mlp.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.jit.save(scripted, str(path))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for task in TASKS:
        path = build(task, args.seed)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        print(
            f"{path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path}"
            f"  {path.stat().st_size / 1024:.0f} KiB  sha256 {digest}"
        )


if __name__ == "__main__":
    main()
