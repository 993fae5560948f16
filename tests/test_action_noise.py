"""The worker's action noise (weak-policy datasets): what is applied, what is logged.

Real jobs on the simulator with the bundled scripted policies (Push really pushes the
cube, Lift holds the fingers against gravity), noise as in the paper (0.2 Nm every 8
steps for Push, 0.04 Nm every 4 for Lift). The policy's actions are recomputed here by
the same policy class on the logged observations: the logged ``policy_actions`` are
what the policy answered, and the logged ``actions`` minus them are the noise.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from policies import SCRIPTED_PUSH_DIR
from scipy.stats import chi2

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.datasets.records import EpisodeRecord
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.spaces import ObservationCodec, action_space
from trifinger_cluster.policy_interface.tasks import (
    LIFT,
    PUSH,
    TORQUE_LIMIT_NM,
    Task,
)
from trifinger_cluster.worker.action_noise import (
    NOISE_PERIOD_KEY,
    NOISE_SEED_KEY,
    NOISE_STD_KEY,
    EpisodeActionNoise,
    episode_noise_seed,
)
from trifinger_cluster.worker.control_loop import ClockMode
from trifinger_cluster.worker.job import JobRunner, JobSpec, PolicyLaunch

SCRIPTED_POLICIES = {
    PUSH.name: "scripted_push_example.policies.ScriptedPushPolicy",
    LIFT.name: "scripted_push_example.policies.HoldStillLiftPolicy",
}
JOB_ID = 4711
#: Probability of a false alarm of each std check (two-sided chi-square bounds)
FALSE_ALARM = 1e-4


# -- the noise on its own ---------------------------------------------------------------
def test_the_same_seed_draws_the_same_noise_and_episodes_differ() -> None:
    noise = ActionNoise(std_nm=0.2, period_steps=8)
    seeds = [episode_noise_seed(JOB_ID, episode) for episode in range(3)]
    assert len(set(seeds)) == 3
    assert seeds[0] == episode_noise_seed(JOB_ID, 0)
    assert episode_noise_seed(JOB_ID + 1, 0) not in seeds
    assert all(0 <= seed < 2**32 for seed in seeds)  # exact as the log's float extra

    def series(seed: int) -> np.ndarray:
        drawn = EpisodeActionNoise(noise, seed)
        return np.array([drawn.at(step) for step in range(40)])

    first = series(seeds[0])
    assert np.array_equal(first, series(seeds[0]))
    assert not np.array_equal(first[:8], series(seeds[1])[:8])
    blocks = first.reshape(5, 8, 9)
    assert np.all(blocks == blocks[:, :1]), "held for 8 steps"
    assert np.all(np.diff(blocks[:, 0], axis=0) != 0), "redrawn every 8 steps"

    # skipping steps (an episode's log starts at step 0; a caller may ask later) draws
    # the blocks in between all the same
    skipping = EpisodeActionNoise(noise, seeds[0])
    assert np.array_equal(skipping.at(33), first[33])
    with pytest.raises(ValueError, match="before"):
        skipping.at(3)


def test_noisy_torques_are_clipped_to_the_limit() -> None:
    drawn = EpisodeActionNoise(ActionNoise(std_nm=0.397, period_steps=1), seed=3)
    action = np.full(9, 0.39, dtype=np.float32)
    applied = np.array([drawn.apply(step, action) for step in range(200)])
    assert applied.dtype == np.float64
    assert applied.max() == TORQUE_LIMIT_NM and applied.min() >= -TORQUE_LIMIT_NM
    assert 0 < np.mean(applied == TORQUE_LIMIT_NM) < 1


# -- real jobs --------------------------------------------------------------------------
def run_scripted_job(
    tmp_path: Path, task: Task, n_episodes: int, episode_length: int, noise: ActionNoise | None
) -> tuple[list[EpisodeRecord], Path]:
    spec = JobSpec(
        task=task,
        robot_id=3,
        policy_class=SCRIPTED_POLICIES[task.name],
        n_episodes=n_episodes,
        clock=ClockMode.FAST,
        charge_policy_time=False,
        episode_length=episode_length,
        post_job_checks=False,
        action_noise=noise,
        info={"job_id": JOB_ID},
    )
    out = tmp_path / "out"
    runner = JobRunner(spec, out, launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]))
    outcome = runner.run()
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    return runner.records, out / "episodes.hdf5"


def recomputed_policy_actions(task: Task, record: EpisodeRecord) -> np.ndarray:
    """The scripted policy's answers to the logged observations, computed here."""
    if str(SCRIPTED_PUSH_DIR) not in sys.path:
        sys.path.insert(0, str(SCRIPTED_PUSH_DIR))
    from scripted_push_example import policies

    policy_class: Any = getattr(policies, SCRIPTED_POLICIES[task.name].rsplit(".", 1)[1])
    codec = ObservationCodec(task)
    policy = policy_class(action_space(), None, record.n_steps)
    policy.reset()
    return np.array([policy.get_action(codec.unflatten(flat)) for flat in record.observations])


def assert_policy_saw_the_applied_action(task: Task, record: EpisodeRecord) -> None:
    """Observation k+1's ``action`` is action k as applied (as a robot reports it)."""
    codec = ObservationCodec(task)
    shown = np.array([codec.unflatten(flat)["action"] for flat in record.observations[1:]])
    assert np.array_equal(shown, record.actions[:-1].astype(np.float32))


def std_bounds(n_draws: int, std: float) -> tuple[float, float]:
    """Where the root mean square of ``n_draws`` independent N(0, std²) values lies but
    with probability FALSE_ALARM: n s² / std² is chi-square with n degrees of freedom
    (the mean is known to be 0)."""
    low, high = chi2.ppf([FALSE_ALARM / 2, 1 - FALSE_ALARM / 2], n_draws)
    return std * float(np.sqrt(low / n_draws)), std * float(np.sqrt(high / n_draws))


@pytest.mark.parametrize(
    ("task", "noise", "n_episodes", "episode_length"),
    [
        # two episodes: each its own seed (one cube reset between them costs ~2 s)
        (PUSH, ActionNoise(std_nm=0.2, period_steps=8), 2, 160),
        (LIFT, ActionNoise(std_nm=0.04, period_steps=4), 1, 200),
    ],
    ids=["push-0.2:8", "lift-0.04:4"],
)
def test_logged_actions_are_the_policys_plus_the_requested_noise(
    tmp_path: Path, task: Task, noise: ActionNoise, n_episodes: int, episode_length: int
) -> None:
    records, log_path = run_scripted_job(tmp_path, task, n_episodes, episode_length, noise)
    assert len(records) == n_episodes
    log = read_episodes(log_path)
    info = json.loads((log_path.parent / "info.json").read_text())
    assert info["action_noise"] == str(noise)
    period = noise.period_steps
    n_blocks = episode_length // period
    held: list[np.ndarray] = []  # per (episode, block): the noise of its unclipped joints
    unclipped_entries: list[np.ndarray] = []
    for i, record in enumerate(records):
        assert record.n_steps == episode_length
        assert record.policy_actions is not None
        # the log keeps both as float32 (as the datasets do); the checks below are on
        # the episode's record, in the float64 the robot was given
        steps = log.steps_of(i)
        assert log.policy_actions is not None
        assert np.array_equal(log.actions[steps], record.actions.astype(np.float32))
        assert np.array_equal(log.policy_actions[steps], record.policy_actions.astype(np.float32))
        # the policy answered as the policy does, and saw only the applied actions
        assert np.array_equal(record.policy_actions, recomputed_policy_actions(task, record))
        assert_policy_saw_the_applied_action(task, record)
        # the episode names its noise, and its seed redraws it
        seed = episode_noise_seed(JOB_ID, i)
        assert record.extra == {
            NOISE_STD_KEY: noise.std_nm,
            NOISE_PERIOD_KEY: period,
            NOISE_SEED_KEY: seed,
        }
        assert log.extra[i] == record.extra
        redrawn = EpisodeActionNoise(noise, seed)
        noisy_sum = record.policy_actions + np.array([redrawn.at(k) for k in range(episode_length)])
        beyond = np.abs(noisy_sum) > TORQUE_LIMIT_NM
        # unclipped: the sum itself; clipped: exactly at the limit, on the sum's side
        assert np.array_equal(record.actions[~beyond], noisy_sum[~beyond])
        assert np.array_equal(record.actions[beyond], np.sign(noisy_sum[beyond]) * TORQUE_LIMIT_NM)

        difference = record.actions - record.policy_actions
        clipped = np.abs(record.actions) == TORQUE_LIMIT_NM
        blocks = difference.reshape(n_blocks, period, 9)
        free = ~clipped.reshape(n_blocks, period, 9)
        # per block and joint: its noise, seen at any unclipped step (NaN: none)
        block_noise = np.full((n_blocks, 9), np.nan)
        for b in range(n_blocks):
            for joint in range(9):
                values = blocks[b, free[b, :, joint], joint]
                if values.size:
                    # constant over the block, up to the float64 rounding of (a + n) - a
                    np.testing.assert_allclose(values, values[0], rtol=0, atol=1e-15)
                    block_noise[b, joint] = values[0]
        held.append(block_noise)
        unclipped_entries.append(difference[~clipped])
        # a fresh draw in every block: consecutive blocks differ in every joint
        both = ~np.isnan(block_noise[1:]) & ~np.isnan(block_noise[:-1])
        assert np.all(block_noise[1:][both] != block_noise[:-1][both])

    # The statistics are those of one fixed seed on a bit-reproducible job (fast clock,
    # uncharged): the test cannot flake; FALSE_ALARM is the chance that a correct noise
    # would fail it with some other seed. The entries of a block are one draw repeated,
    # so the sample size behind a std is the number of draws, not of entries. Every
    # unclipped logged difference was shown above to be its seeded draw, so the draws'
    # std is the logged noise's; over the unclipped entries it is biased slightly low
    # (clipping takes the largest draws: ~10 % of Push's entries, ~5 % off the std), well
    # inside the bounds (0.86 to 1.15 times the amplitude for Push's 351 draws).
    draws = np.concatenate(held)
    draws = draws[~np.isnan(draws)]
    entries = np.concatenate(unclipped_entries)
    low, high = std_bounds(draws.size, noise.std_nm)
    for name, values in (("draws", draws), ("unclipped entries", entries)):
        rms = float(np.sqrt(np.mean(values**2)))
        assert low <= rms <= high, (name, rms, (low, high), draws.size)
    # zero mean: within 4 standard errors
    assert abs(float(np.mean(draws))) <= 4 * noise.std_nm / np.sqrt(draws.size)


def test_without_noise_the_policys_actions_are_applied_and_logged_as_before(
    tmp_path: Path,
) -> None:
    records, log_path = run_scripted_job(tmp_path, PUSH, 1, 60, noise=None)
    log = read_episodes(log_path)
    assert log.policy_actions is None
    info = json.loads((log_path.parent / "info.json").read_text())
    assert info["action_noise"] is None
    for i, record in enumerate(records):
        assert record.policy_actions is None
        assert record.extra == {}
        assert np.array_equal(record.actions, recomputed_policy_actions(PUSH, record))
        assert_policy_saw_the_applied_action(PUSH, record)
        assert np.array_equal(log.actions[log.steps_of(i)], record.actions.astype(np.float32))
