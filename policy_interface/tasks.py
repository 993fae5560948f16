"""The task constants: one place for every number the control loop and metrics use.

Values follow the offline-RL benchmark (Gürtler et al., ICLR 2023) and
``trifinger_rl_datasets.task_params``.
"""

from __future__ import annotations

from dataclasses import dataclass

from .protocol.names import TaskName as TaskName

#: Robot control rate: one tick is one millisecond.
TICKS_PER_SECOND = 1000
#: One policy step lasts this many robot ticks (50 Hz policy).
TICKS_PER_STEP = 20
#: One policy step in seconds of robot time.
STEP_SECONDS = TICKS_PER_STEP / TICKS_PER_SECOND
#: Torque limit of every TriFingerPro joint in Nm.
TORQUE_LIMIT_NM = 0.397
N_JOINTS = 9
#: Joint position of the fingers at the start of every episode.
INITIAL_FINGER_POSITION = (0.0, 0.9, -2.0) * 3

#: Success thresholds at the last step of an episode.
SUCCESS_POSITION_THRESHOLD_M = 0.02
SUCCESS_ANGLE_THRESHOLD_DEG = 22.0

#: Reward kernel parameters: ``4 * mean(1 / (exp(30 d) + 2 + exp(-30 d)))``.
REWARD_KERNEL_WEIGHT = 4.0
REWARD_KERNEL_SCALE = 30.0
REWARD_KERNEL_OFFSET = 2.0

#: Cube edge length in metres; its 8 corners are the keypoints.
CUBE_WIDTH_M = 0.065
N_KEYPOINTS = 8
#: Radius of the arena (the bowl inside the barrier), metres.
ARENA_RADIUS_M = 0.195


@dataclass(frozen=True)
class Task:
    """Everything that differs between Push and Lift."""

    name: TaskName
    #: Policy steps per episode.
    episode_length: int
    #: Fixed wait between observation and action, in ticks (the policy's time budget).
    obs_action_delay: int
    #: ``trifinger_simulation.tasks.move_cube`` goal difficulty.
    difficulty: int
    #: Episodes in one job on one robot.
    default_episodes_per_job: int
    #: Key of the policy class in trifinger.toml.
    toml_policy_key: str

    @property
    def checks_orientation(self) -> bool:
        return self.difficulty == 4

    @property
    def episode_ticks(self) -> int:
        return self.episode_length * TICKS_PER_STEP


PUSH = Task(
    name=TaskName.PUSH,
    episode_length=750,
    obs_action_delay=10,
    difficulty=1,
    default_episodes_per_job=8,
    toml_policy_key="push_policy",
)
LIFT = Task(
    name=TaskName.LIFT,
    episode_length=1500,
    obs_action_delay=2,
    difficulty=4,
    default_episodes_per_job=6,
    toml_policy_key="lift_policy",
)

TASKS: dict[TaskName, Task] = {PUSH.name: PUSH, LIFT.name: LIFT}


class UnknownTaskError(ValueError):
    pass


#: the longest episode a job may ask for (``episode_length``): a Lift episode
MAX_EPISODE_STEPS = max(PUSH.episode_length, LIFT.episode_length)


def get_task(name: str | TaskName) -> Task:
    """Return the task called ``name`` ("push" or "lift")."""
    try:
        return TASKS[TaskName(name)]
    except ValueError:
        known = ", ".join(t.value for t in TaskName)
        raise UnknownTaskError(f"unknown task {name!r}; use one of: {known}") from None
