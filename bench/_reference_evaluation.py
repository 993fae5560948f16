"""The reference's ``evaluate_sim`` as a whole process, for ``full_job_vs_reference.py``.

``python -m trifinger_rl_datasets.evaluate_sim`` itself fails with the installed
gymnasium (``gym.make`` wraps the env in ``OrderEnforcing``, which has no ``sim_env``),
so this is its ``main`` with ``.unwrapped``: the same env, policy and
``Evaluation.evaluate``. Prints the result and the seconds ``evaluate`` took.

    python bench/_reference_evaluation.py POLICY_CLASS N_EPISODES
"""

from __future__ import annotations

import json
import sys
import time
import typing

import gymnasium as gym
from trifinger_rl_datasets import Evaluation, TriFingerDatasetEnv
from trifinger_rl_datasets.evaluate_sim import load_policy_class


def main() -> int:
    policy_class, n_episodes = sys.argv[1], int(sys.argv[2])
    policy_type = load_policy_class(policy_class)
    config = policy_type.get_policy_config()
    env = typing.cast(
        TriFingerDatasetEnv,
        gym.make(
            "trifinger-cube-push-sim-expert-v0",
            disable_env_checker=True,
            visualization=False,
            flatten_obs=config.flatten_obs,
            image_obs=config.image_obs,
        ).unwrapped,
    )
    policy = policy_type(env.action_space, env.observation_space, env.sim_env.episode_length)
    started = time.perf_counter()
    result = Evaluation(env).evaluate(policy=policy, n_episodes=n_episodes)
    print(f"evaluate_s {time.perf_counter() - started:.3f}")
    print("Evaluation result: ")
    print(json.dumps(result, indent=4, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
