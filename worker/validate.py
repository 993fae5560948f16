"""The validator a researcher runs before submitting: the job runner's own checks.

It copies the policy folder into a fresh job folder, checks ``trifinger.toml``, builds
the package in the same sandbox the robots use, loads the policy, and runs a few steps
on a simulated robot on the fast clock, charging the policy's compute time. Whatever
it reports would also break the job on a robot.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, Task
from trifinger_cluster.policy_interface.untrusted_text import safe_text

from .control_loop import ClockMode
from .job import EPISODES_FILE, USER_STDERR_FILE, JobOrder
from .repository_job import RepositoryJobRequest, run_repository_job
from .settings import WorkerSettings

DEFAULT_VALIDATION_STEPS = 20
#: How much of the policy's stderr a failed check quotes
STDERR_TAIL_LINES = 25
#: Slow steps named one by one in the timing check; the rest are counted
SLOW_STEPS_LISTED = 5
TIMING_HINT = (
    "make get_action faster than the budget: warm your model up in __init__ (a few calls "
    "on a dummy observation), keep torch.set_num_threads(1), and move slow set-up out of "
    "get_action"
)


@dataclass
class Check:
    name: str
    passed: bool
    detail: str


@dataclass
class ValidationReport:
    task: str | None
    checks: list[Check] = field(default_factory=list)
    #: the job folder (build log, user_stdout/stderr.txt, episodes.hdf5), if kept
    kept_dir: Path | None = None

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "task": self.task,
            "checks": [c.__dict__ for c in self.checks],
            "kept_dir": None if self.kept_dir is None else str(self.kept_dir),
        }


def validate_policy(
    path: Path,
    task_name: str | None,
    settings: WorkerSettings,
    steps: int = DEFAULT_VALIDATION_STEPS,
    keep: bool = False,
) -> ValidationReport:
    """Validate the policy at ``path``; with ``keep`` the job folder stays for reading."""
    report = ValidationReport(task=task_name)
    try:
        config = load_experiment_config(path)
        task: Task = config.resolve_task(task_name)
    except (ExperimentConfigError, ValueError) as error:
        report.checks.append(Check("trifinger.toml", False, str(error)))
        return report
    report.task = task.name.value
    report.checks.append(
        Check("trifinger.toml", True, f"{task.name.value} policy {config.policy_for(task)}")
    )
    order = JobOrder(
        task=task,
        robot_id=1,
        n_episodes=1,
        clock=ClockMode.FAST,
        charge_policy_time=True,
        episode_length=steps,
        post_job_checks=False,
    )
    request = RepositoryJobRequest(repository=str(path), ref="", order=order, local_source=path)
    if keep:
        job_dir = Path(tempfile.mkdtemp(prefix="trifinger-validate-"))
        report.kept_dir = job_dir
        _run_checks(report, request, job_dir / "job", settings, task)
        return report
    with tempfile.TemporaryDirectory(prefix="trifinger-validate-") as tmp:
        _run_checks(report, request, Path(tmp) / "job", settings, task)
    return report


def _run_checks(
    report: ValidationReport,
    request: RepositoryJobRequest,
    job_dir: Path,
    settings: WorkerSettings,
    task: Task,
) -> None:
    outcome = run_repository_job(request, job_dir, settings)
    out = outcome.out_dir
    # the repository's build and the policy wrote these: shown safe on the terminal
    build_log = safe_text((out / "build_output.txt").read_text(errors="replace"))
    message = outcome.message
    if outcome.status is JobStatus.SUCCEEDED:
        built = (
            "no packaging metadata: the repository root goes on the import path"
            if build_log.startswith("no pyproject.toml")
            else "installed in the sandbox"
        )
        report.checks.append(Check("build", True, built))
        report.checks.append(Check("policy loads", True, "constructed in the sandbox"))
        report.checks.append(
            timing_check(out / EPISODES_FILE, task, outcome.report.get("warm_up_ms", []))
        )
        return
    if message.startswith("build failed"):
        detail = message + ("\n" + build_log[-2000:] if build_log.strip() else "")
        report.checks.append(Check("build", False, detail))
        return
    report.checks.append(Check("build", True, "installed in the sandbox"))
    stderr_tail = _tail(out / USER_STDERR_FILE, STDERR_TAIL_LINES)
    if stderr_tail:
        message += f"\nthe policy's stderr (last {STDERR_TAIL_LINES} lines):\n{stderr_tail}"
    report.checks.append(Check("policy runs", False, message))


def _tail(path: Path, lines: int) -> str:
    try:
        text = safe_text(path.read_text(errors="replace"))
    except OSError:
        return ""
    return "\n".join(text.rstrip("\n").splitlines()[-lines:])


def timing_check(episodes_file: Path, task: Task, warm_up_ms: list[float]) -> Check:
    """On time from step 1: step 0 is awaited (the first action), and the job has
    warmed the policy up before it, as a robot's job does."""
    log = read_episodes(episodes_file)
    latency_ms = np.asarray(log.policy_latency_s) * 1000.0
    late_ticks = np.asarray(log.late_ticks)
    budget_ms = task.obs_action_delay * 1000.0 / TICKS_PER_SECOND
    slow = np.flatnonzero(late_ticks > 0)
    warm_up = (
        f"; warm-up before the episode (not timed): "
        f"{', '.join(f'{ms:.1f}' for ms in warm_up_ms)} ms"
        if warm_up_ms
        else ""
    )
    detail = (
        f"{len(latency_ms)} steps, policy time p50 {np.percentile(latency_ms, 50):.2f} ms, "
        f"max {latency_ms.max():.2f} ms, budget {budget_ms:g} ms; {len(slow)} late steps"
        f"{warm_up}"
    )
    if slow.size:
        listed = ", ".join(
            f"step {k}: {latency_ms[k]:.1f} ms ({late_ticks[k]} ms late)"
            for k in slow[:SLOW_STEPS_LISTED]
        )
        more = f" and {slow.size - SLOW_STEPS_LISTED} more" if slow.size > SLOW_STEPS_LISTED else ""
        detail += f"\nslow: {listed}{more}\nhint: {TIMING_HINT}"
    return Check("timing", slow.size == 0, detail)


def report_json(report: ValidationReport) -> str:
    return json.dumps(report.to_dict(), indent=2)
