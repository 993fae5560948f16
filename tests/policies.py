"""Helpers that write small policy packages (``trifinger.toml`` + package) into a temp dir.

A policy directory looks like a user's repository::

    <dir>/trifinger.toml            [trifinger_rl_experiment] task + <task>_policy
    <dir>/<package>/__init__.py
    <dir>/<package>/policies.py     class Policy(PolicyBase) with the given get_action

The policy runs in a real policy process (``PolicyProcess``), so everything it wants to
tell a test goes through files: ``POLICY_DIR`` (the package folder) is defined in the
generated module for that purpose.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "test_policy_pkg"
CLASS_NAME = "Policy"

_HEADER = '''\
"""A policy written by the tests."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from trifinger_cluster.policy_interface.policy_base import PolicyBase, PolicyConfig

POLICY_DIR = Path(__file__).resolve().parent
'''

_CLASS_TEMPLATE = """
class {class_name}(PolicyBase):
    def __init__(self, action_space, observation_space, episode_length):
        self.action_space = action_space
        self.observation_space = observation_space
        self.episode_length = episode_length
        self.step = 0
        self.episode = -1

    @staticmethod
    def get_policy_config():
        return {config}

    def reset(self):
        self.episode += 1
        self.step = 0

    def get_action(self, observation):
        if self.episode < 0:
            # the job's warm-up calls before the first reset(): the behaviour under test
            # belongs to the episodes, unless the test gives a body for them
{warm_up}
        try:
{body}
        finally:
            self.step += 1
"""


@dataclass(frozen=True)
class PolicyDir:
    """A policy repository written into a temp dir."""

    #: the repository folder (holds trifinger.toml, goes on PYTHONPATH)
    path: Path
    #: ``package.module.Class``
    class_path: str
    #: the package folder, where the policy may write what it saw
    package_dir: Path


def write_policy(
    tmp_path: Path,
    body: str,
    task: str = "push",
    config: str | None = None,
    name: str = "policy",
    extra: str = "",
    toml: str | None = None,
    warm_up: str = "return np.zeros(9)",
) -> PolicyDir:
    """Write a policy package into ``tmp_path / name``.

    ``body`` is either the body of ``get_action(self, observation)`` (it may use
    ``self.step``, the step within the episode, and ``self.episode``, counted by
    ``reset``) or, when it contains ``class Policy``, the full source of the class.
    ``config`` is a Python expression for ``get_policy_config()``, e.g.
    ``"PolicyConfig(flatten_obs=False)"``. ``extra`` is module-level code placed
    before the class. ``toml`` replaces the generated ``trifinger.toml``. ``warm_up`` is
    the body for the job's warm-up calls, made before the first ``reset()``.
    """
    root = tmp_path / name
    package_dir = root / PACKAGE
    package_dir.mkdir(parents=True)
    (package_dir / "__init__.py").write_text("", encoding="utf-8")
    body = textwrap.dedent(body).strip("\n")
    if f"class {CLASS_NAME}" in body:
        class_source = "\n" + body + "\n"
    else:
        class_source = _CLASS_TEMPLATE.format(
            class_name=CLASS_NAME,
            config=config or "PolicyConfig()",
            body=textwrap.indent(body, " " * 12),
            warm_up=textwrap.indent(textwrap.dedent(warm_up).strip("\n"), " " * 12),
        )
    source = _HEADER + "\n" + textwrap.dedent(extra) + "\n" + class_source
    (package_dir / "policies.py").write_text(source, encoding="utf-8")
    class_path = f"{PACKAGE}.policies.{CLASS_NAME}"
    if toml is None:
        toml = f'[trifinger_rl_experiment]\ntask = "{task}"\n{task}_policy = "{class_path}"\n'
    (root / "trifinger.toml").write_text(toml, encoding="utf-8")
    return PolicyDir(path=root, class_path=class_path, package_dir=package_dir)


#: get_action bodies used by several test files
ZERO_TORQUE = "return np.zeros(9)"
#: a deterministic closed-loop policy (flat observations): its torques depend on the step
#: and on what it observes, so any difference between two runs grows
DETERMINISTIC = """
phase = np.sin(0.3 * self.step + np.arange(9))
action = 0.2 * phase - 0.05 * np.tanh(observation[:9])
return np.clip(action, -0.397, 0.397)
"""


#: module-level code (``extra=``) for policies that write to the wire themselves, past
#: the policy host: its two fds (from the host's command line) and raw frames
RAW_WIRE = '''
import struct

READ_FD = int(sys.argv[sys.argv.index("--read-fd") + 1])
WRITE_FD = int(sys.argv[sys.argv.index("--write-fd") + 1])


def frame(step, kind=6, payload=bytes(72), magic=b"TF"):
    """A raw frame; by default a valid ACTION (kind 6) of 9 zero torques for ``step``."""
    return struct.pack("<2sBBII", magic, kind, 0, step, len(payload)) + payload
'''


#: uniformly random torques in the whole allowed range, seeded per episode: the fingers
#: thrash and knock the cube about
RANDOM_TORQUE = """
if self.step == 0:
    self.rng = np.random.default_rng(1000 + self.episode)
return self.rng.uniform(-0.397, 0.397, 9).astype(np.float32)
"""

#: the bundled scripted Push policy: it really pushes the cube to the goal
SCRIPTED_PUSH_DIR = Path(__file__).resolve().parent.parent / "examples" / "scripted_push"
SCRIPTED_PUSH_CLASS = "scripted_push_example.policies.ScriptedPushPolicy"


def run_scripted_push(
    out: Path,
    n_episodes: int,
    steps: int,
    *,
    clock: str = "fast",
    post_job_checks: bool = False,
    robot_id: int = 1,
    realtime_gate_file: Path | None = None,
) -> Path:
    """A real Push job of the bundled scripted policy on the simulator, in this process
    (no sandbox); returns its episode log. The job must succeed."""
    from trifinger_cluster.policy_interface.protocol.names import ClockMode, JobStatus
    from trifinger_cluster.policy_interface.tasks import PUSH
    from trifinger_cluster.worker.job import JobRunner, JobSpec, PolicyLaunch

    spec = JobSpec(
        task=PUSH,
        robot_id=robot_id,
        policy_class=SCRIPTED_PUSH_CLASS,
        n_episodes=n_episodes,
        clock=ClockMode(clock),
        charge_policy_time=False,
        episode_length=steps,
        post_job_checks=post_job_checks,
    )
    runner = JobRunner(
        spec,
        out,
        launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]),
        realtime_gate_file=realtime_gate_file,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    return out / "episodes.hdf5"


def scripted_push_repo(path: Path) -> Path:
    """A copy of examples/scripted_push as a researcher's git repository (branch main)."""
    import shutil
    import subprocess

    shutil.copytree(
        SCRIPTED_PUSH_DIR,
        path,
        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".git"),
    )
    for command in (
        ["init", "-q", "-b", "main"],
        ["add", "-A"],
        ["-c", "user.name=researcher", "-c", "user.email=r@example.org", "commit", "-qm", "push"],
    ):
        subprocess.run(["git", "-C", str(path), *command], check=True)
    return path


def cube_travel_m(episodes_hdf5: Path) -> list[float]:
    """How far the cube got from where it started, per episode of a log (tracked
    position, the farthest step): tells a policy that pushes the cube from one that never
    touches it."""
    import numpy as np

    from trifinger_cluster.datasets.episode_log import read_episodes
    from trifinger_cluster.policy_interface.spaces import ObservationCodec
    from trifinger_cluster.policy_interface.tasks import PUSH

    log = read_episodes(episodes_hdf5)
    codec = ObservationCodec(PUSH)
    travel = []
    for i in range(log.n_episodes):
        steps = log.observations[log.steps_of(i)].astype(np.float64)
        positions = np.array(
            [codec.unflatten(s)["achieved_goal"]["object_position"] for s in steps]
        )
        travel.append(float(np.max(np.linalg.norm(positions - positions[0], axis=1))))
    return travel
