"""The worker's action noise for weak-policy datasets: one episode's noise, reproducibly.

The paper's weak-policy datasets add Gaussian noise to the policy's torques, one draw
per joint held for a few steps (0.2 Nm every 8 steps for Push, 0.04 Nm every 4 for
Lift). :class:`EpisodeActionNoise` is that noise for one episode: a fresh draw of
``N_JOINTS`` values at steps 0, ``period``, ``2 period``, ..., held in between, from a
generator seeded by one integer (:func:`episode_noise_seed` of the job and the episode),
which the episode log keeps so that any episode's noise can be drawn again.

The noisy torque is clipped to ±``TORQUE_LIMIT_NM``: the robot clips its torques to
that limit anyway, and clipping here makes the logged action the torque that acted.
"""

from __future__ import annotations

import numpy as np

from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.tasks import N_JOINTS, TORQUE_LIMIT_NM

#: ``EpisodeRecord.extra`` keys under which an episode records its noise
NOISE_STD_KEY = "action_noise_std_nm"
NOISE_PERIOD_KEY = "action_noise_period_steps"
NOISE_SEED_KEY = "action_noise_seed"


def episode_noise_seed(job_seed: int, episode_index: int) -> int:
    """The seed of one episode's noise: a 32-bit integer (exact in the float the
    episode log's ``extra`` stores), different for every (job, episode)."""
    sequence = np.random.SeedSequence([job_seed, episode_index])
    return int(sequence.generate_state(1, dtype=np.uint32)[0])


class EpisodeActionNoise:
    """Gaussian noise of ``noise.std_nm`` per joint, redrawn every ``noise.period_steps``
    steps from the episode's first step; the same ``seed`` gives the same noise."""

    def __init__(self, noise: ActionNoise, seed: int) -> None:
        self.noise = noise
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._block = -1
        self._current = np.zeros(N_JOINTS)

    def at(self, step: int) -> np.ndarray:
        """The noise of ``step`` (steps are visited in order, as the loop runs them)."""
        block = step // self.noise.period_steps
        if block < self._block:
            raise ValueError(f"step {step} is before the noise's current block {self._block}")
        while self._block < block:
            # blocks are drawn in order, so the noise of a step never depends on which
            # steps were asked for before it
            self._current = self._rng.normal(0.0, self.noise.std_nm, N_JOINTS)
            self._block += 1
        return self._current.copy()

    def apply(self, step: int, action: np.ndarray) -> np.ndarray:
        """The torque applied at ``step``: the policy's ``action`` plus the noise,
        clipped to the torque limit (float64)."""
        noisy: np.ndarray = np.asarray(action, dtype=np.float64) + self.at(step)
        np.clip(noisy, -TORQUE_LIMIT_NM, TORQUE_LIMIT_NM, out=noisy)
        return noisy

    def extra(self) -> dict[str, float]:
        """What the episode log keeps to name and redraw this noise."""
        return {
            NOISE_STD_KEY: float(self.noise.std_nm),
            NOISE_PERIOD_KEY: float(self.noise.period_steps),
            NOISE_SEED_KEY: float(self.seed),
        }
