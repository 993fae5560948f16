"""Run a policy in the reference simulator before submitting it to the cluster.

    python examples/check_with_reference.py push my_pkg.policies.MyPushPolicy --steps 50

Uses ``trifinger_rl_datasets.SimTriFingerCubeEnv`` with the settings of the real
benchmark (keypoint observations; Push: difficulty 1 with a 10 ms observation-action
delay, Lift: difficulty 4 with 2 ms), flattens observations for policies that ask for
it exactly as the datasets do, and prints the return, the cube's distance to the goal
and how long ``get_action`` took. (``reset()`` already takes the first step, so an
episode of N steps calls the policy N - 1 times.) The reference simulator waits for
the policy, so a slow policy is never late here; on a robot it would be: compare the
timing with the budget.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import trifinger_simulation.tasks.move_cube as move_cube
from trifinger_rl_datasets import PolicyBase, SimTriFingerCubeEnv

#: (difficulty, observation-action delay in ms, time budget in ms) per task.
TASK_SETTINGS: dict[str, tuple[int, int, float]] = {
    "push": (1, 10, 10.0),
    "lift": (4, 2, 2.0),
}


@dataclass
class EpisodeResult:
    episode_return: float
    initial_distance: float
    final_distance: float
    policy_times_s: np.ndarray


def load_policy_class(class_path: str) -> type[PolicyBase]:
    module_name, _, class_name = class_path.rpartition(".")
    if not module_name:
        raise SystemExit(f"policy class must look like 'package.module.Class': {class_path!r}")
    return getattr(importlib.import_module(module_name), class_name)  # type: ignore[no-any-return]


def cube_goal_distance(obs: dict[str, Any]) -> float:
    """Distance of the cube's centre to the goal's; Lift goals are given as keypoints."""
    goal = obs["desired_goal"]
    if "object_position" in goal:
        goal_position = np.asarray(goal["object_position"])
    else:
        goal_position = np.asarray(goal["object_keypoints"]).mean(axis=0)
    return float(np.linalg.norm(obs["camera_observation"]["object_position"] - goal_position))


def run_episode(env: SimTriFingerCubeEnv, policy: PolicyBase, flatten: bool) -> EpisodeResult:
    obs, _ = env.reset()
    policy.reset()
    initial_distance = cube_goal_distance(obs)
    times: list[float] = []
    episode_return = 0.0
    truncated = False
    while not truncated:
        policy_obs = gym.spaces.flatten(env.observation_space, obs) if flatten else obs
        start = time.perf_counter()
        action = policy.get_action(policy_obs)
        times.append(time.perf_counter() - start)
        action = np.asarray(action)
        if action.shape != (9,) or not np.all(np.isfinite(action)):
            raise SystemExit(f"step {len(times)}: bad action {action!r}")
        # The environment refuses out-of-range torques (ValueError) like the cluster does.
        obs, reward, _, truncated, _ = env.step(action)
        episode_return += float(reward)
    return EpisodeResult(
        episode_return, initial_distance, cube_goal_distance(obs), np.asarray(times)
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=sorted(TASK_SETTINGS))
    parser.add_argument("policy_class", help="e.g. my_pkg.policies.MyPolicy")
    parser.add_argument("--steps", type=int, default=50, help="episode length (default 50)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="seeds cube start and goal")
    args = parser.parse_args(argv)

    difficulty, delay_ms, budget_ms = TASK_SETTINGS[args.task]
    # The initial cube pose comes from numpy's global RNG, the goal from the RNG of
    # trifinger_simulation's move_cube module: seed both for a repeatable run.
    np.random.seed(args.seed)
    move_cube.seed(args.seed)
    env = SimTriFingerCubeEnv(
        episode_length=args.steps,
        difficulty=difficulty,
        keypoint_obs=True,
        obs_action_delay=delay_ms,
        visualization=False,
    )
    policy_class = load_policy_class(args.policy_class)
    config = policy_class.get_policy_config()
    if config.image_obs:
        raise SystemExit("image observations are not supported by this check")
    observation_space = (
        gym.spaces.flatten_space(env.observation_space)
        if config.flatten_obs
        else env.observation_space
    )
    policy = policy_class(env.action_space, observation_space, args.steps)

    all_times = []
    for episode in range(args.episodes):
        result = run_episode(env, policy, config.flatten_obs)
        all_times.append(result.policy_times_s)
        print(
            f"episode {episode}: return {result.episode_return:.3f}"
            f"  cube-goal distance {result.initial_distance * 100:.1f} cm"
            f" -> {result.final_distance * 100:.1f} cm"
            f"  mean policy time {result.policy_times_s.mean() * 1e3:.3f} ms/step"
        )
    times_ms = np.concatenate(all_times) * 1e3
    p50, p99 = np.percentile(times_ms, [50, 99])
    print(
        f"get_action over {times_ms.size} steps: mean {times_ms.mean():.3f} ms,"
        f" p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {times_ms.max():.3f} ms"
        f" (budget on a robot: {budget_ms:g} ms)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
