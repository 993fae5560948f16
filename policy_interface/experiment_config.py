"""Parsing and validation of a policy repository's ``trifinger.toml``.

Format (the same as the public TriFinger RL cluster)::

    [trifinger_rl_experiment]
    task = "push"                              # optional: the default task
    push_policy = "my_package.policies.PushPolicy"
    lift_policy = "my_package.policies.LiftPolicy"
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .tasks import TASKS, Task, TaskName, UnknownTaskError, get_task

CONFIG_FILE_NAME = "trifinger.toml"
SECTION = "trifinger_rl_experiment"
_CLASS_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+$")
_EXAMPLE = 'push_policy = "my_package.module.PolicyClass"'


class ExperimentConfigError(ValueError):
    """trifinger.toml is missing or wrong; the message says how to fix it."""


@dataclass(frozen=True)
class ExperimentConfig:
    default_task: TaskName | None
    policies: dict[TaskName, str]

    def policy_for(self, task: Task) -> str:
        """The class path of the policy for ``task``, or an error naming the key to add."""
        try:
            return self.policies[task.name]
        except KeyError:
            raise ExperimentConfigError(
                f"{CONFIG_FILE_NAME} has no policy for task {task.name.value!r}; add "
                f'{task.toml_policy_key} = "pkg.module.Class" to the [{SECTION}] section'
            ) from None

    def resolve_task(self, requested: str | None) -> Task:
        """The requested task, else the file's ``task``; it must have a policy."""
        if requested is None and self.default_task is None:
            raise ExperimentConfigError(
                f"no task given and {CONFIG_FILE_NAME} sets none; pass --task push|lift or "
                f'add task = "push" to the [{SECTION}] section'
            )
        name = requested if requested is not None else self.default_task
        assert name is not None
        task = get_task(name)
        self.policy_for(task)
        return task


def parse_experiment_config(text: str, source: str = CONFIG_FILE_NAME) -> ExperimentConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ExperimentConfigError(f"{source} is not valid TOML: {error}") from None
    section = data.get(SECTION)
    if not isinstance(section, dict):
        raise ExperimentConfigError(f"{source} has no [{SECTION}] section; add one with {_EXAMPLE}")
    known_keys = {"task"} | {t.toml_policy_key for t in TASKS.values()}
    unknown = sorted(set(section) - known_keys)
    if unknown:
        raise ExperimentConfigError(
            f"{source}: unknown key(s) {', '.join(unknown)} in [{SECTION}]; "
            f"allowed: {', '.join(sorted(known_keys))}"
        )
    default_task: TaskName | None = None
    if "task" in section:
        try:
            default_task = get_task(str(section["task"])).name
        except UnknownTaskError as error:
            raise ExperimentConfigError(f"{source}: {error}") from None
    policies: dict[TaskName, str] = {}
    for task in TASKS.values():
        value = section.get(task.toml_policy_key)
        if value is None:
            continue
        if not isinstance(value, str) or not _CLASS_PATH.match(value):
            raise ExperimentConfigError(
                f"{source}: {task.toml_policy_key} = {value!r} is not a class path; "
                f'write it as "pkg.module.Class"'
            )
        policies[task.name] = value
    if not policies:
        raise ExperimentConfigError(
            f"{source}: [{SECTION}] names no policy; add {_EXAMPLE} "
            f'or lift_policy = "my_package.module.PolicyClass"'
        )
    if default_task is not None and default_task not in policies:
        key = TASKS[default_task].toml_policy_key
        raise ExperimentConfigError(
            f"{source}: task = {default_task.value!r} but {key} is not set; add "
            f'{key} = "pkg.module.Class"'
        )
    return ExperimentConfig(default_task=default_task, policies=policies)


def load_experiment_config(repository: Path) -> ExperimentConfig:
    path = Path(repository) / CONFIG_FILE_NAME
    if not path.is_file():
        raise ExperimentConfigError(
            f"{path} not found; create it with a [{SECTION}] section containing {_EXAMPLE}"
        )
    return parse_experiment_config(path.read_text(encoding="utf-8"), source=str(path))
