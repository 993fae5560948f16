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

from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.job_status import JobStatus
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, Task

from .control_loop import ClockMode
from .hdf5_log import read_episodes
from .job import EPISODES_FILE, JobSpec
from .repository_job import RepositoryJobRequest, run_repository_job
from .settings import WorkerSettings

DEFAULT_VALIDATION_STEPS = 20


@dataclass
class Check:
    name: str
    passed: bool
    detail: str


@dataclass
class ValidationReport:
    task: str | None
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "task": self.task,
            "checks": [c.__dict__ for c in self.checks],
        }


def validate_policy(
    path: Path,
    task_name: str | None,
    settings: WorkerSettings,
    steps: int = DEFAULT_VALIDATION_STEPS,
) -> ValidationReport:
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
    spec = JobSpec(
        task=task,
        robot_id=1,
        policy_class="",
        n_episodes=1,
        clock=ClockMode.FAST,
        charge_policy_time=True,
        episode_length=steps,
        post_job_checks=False,
    )
    request = RepositoryJobRequest(repository=str(path), ref="", spec=spec, local_source=path)
    with tempfile.TemporaryDirectory(prefix="trifinger-validate-") as tmp:
        outcome = run_repository_job(request, Path(tmp) / "job", settings)
        out = outcome.out_dir
        build_log = (out / "build_output.txt").read_text(errors="replace")
        message = outcome.message
        if outcome.status is JobStatus.SUCCEEDED:
            built = (
                "no packaging metadata: the repository root goes on the import path"
                if build_log.startswith("no pyproject.toml")
                else "installed in the sandbox"
            )
            report.checks.append(Check("build", True, built))
            report.checks.append(Check("policy loads", True, "constructed in the sandbox"))
            report.checks.append(_timing_check(out / EPISODES_FILE, task))
            return report
        stage = "build" if message.startswith("build failed") else "run"
        if stage == "build":
            report.checks.append(Check("build", False, message))
        else:
            report.checks.append(Check("build", True, "installed in the sandbox"))
            report.checks.append(Check("policy runs", False, message))
        if stage == "build" and build_log.strip():
            report.checks[-1].detail += "\n" + build_log[-2000:]
    return report


def _timing_check(episodes_file: Path, task: Task) -> Check:
    log = read_episodes(episodes_file)
    latency_ms = np.asarray(log.policy_latency_s) * 1000.0
    budget_ms = task.obs_action_delay * 1000.0 / TICKS_PER_SECOND
    late = int(np.count_nonzero(np.asarray(log.late_ticks) > 0))
    detail = (
        f"{len(latency_ms)} steps, policy time p50 {np.percentile(latency_ms, 50):.2f} ms, "
        f"max {latency_ms.max():.2f} ms, budget {budget_ms:g} ms; {late} late steps"
    )
    return Check("timing", late == 0, detail)


def report_json(report: ValidationReport) -> str:
    return json.dumps(report.to_dict(), indent=2)
