"""Deterministic goals: every submission meets the same goals on a given robot.

The goal of episode ``i`` on robot ``r`` is drawn from the seed's own distribution
(``trifinger_simulation.tasks.move_cube.sample_goal``, difficulty 1 for Push and 4 for
Lift) with a random state seeded from ``(r, i)`` alone.
"""

from __future__ import annotations

import threading

import numpy as np
import trifinger_simulation.tasks.move_cube as move_cube

from trifinger_cluster.datasets.records import Goal
from trifinger_cluster.policy_interface.tasks import Task

#: Changing this changes every robot's goals; it is part of the evaluation protocol.
GOAL_SEED_SALT = 20230501
_sampler_lock = threading.Lock()


def goal_seed(robot_id: int, episode_index: int) -> int:
    sequence = np.random.SeedSequence([GOAL_SEED_SALT, robot_id, episode_index])
    return int(sequence.generate_state(1)[0])


def goal_for(task: Task, robot_id: int, episode_index: int) -> Goal:
    # move_cube samples from a module-level RandomState; swap in a seeded one for the
    # duration of the call so the distribution code stays exactly the seed's.
    with _sampler_lock:
        saved = move_cube.random
        move_cube.random = np.random.RandomState(goal_seed(robot_id, episode_index))
        try:
            pose = move_cube.sample_goal(difficulty=task.difficulty)  # type: ignore[no-untyped-call]
        finally:
            move_cube.random = saved
    return Goal(
        position=np.asarray(pose.position, dtype=np.float64),
        orientation=np.asarray(pose.orientation, dtype=np.float64),
    )
