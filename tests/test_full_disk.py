"""A full disk, whoever filled it, still yields report.json, a self-test and zero torque.

The job's output folder is a small tmpfs of the test's own; while the first episode runs,
the test fills it to the last byte, as another process on the robot PC might.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from policies import SCRIPTED_PUSH_CLASS, SCRIPTED_PUSH_DIR
from small_disk import fill, tmpfs

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.control_loop import ClockMode, StepProgress
from trifinger_cluster.worker.disk_reserve import RESERVE_FILE
from trifinger_cluster.worker.job import REPORT_FILE, JobSpec, PolicyLaunch, run_job

DISK_BYTES = 24 * 1024 * 1024


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with tmpfs(tmp_path / "disk", DISK_BYTES) as mount_point:
        yield mount_point


class FillDuringFirstEpisode:
    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.statuses: list[JobStatus] = []

    def on_status(self, status: JobStatus, message: str) -> None:
        self.statuses.append(status)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        if episode_index == 0:
            fill(self.directory / "filler")

    def on_step(self, progress: StepProgress) -> None:
        pass

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        pass


def test_disk_filled_mid_job_still_gives_a_report_and_a_self_test(small_disk: Path) -> None:
    out = small_disk / "out"
    observer = FillDuringFirstEpisode(small_disk)
    spec = JobSpec(
        task=PUSH,
        robot_id=2,
        policy_class=SCRIPTED_PUSH_CLASS,
        n_episodes=2,
        clock=ClockMode.FAST,
        episode_length=200,
    )
    outcome = run_job(
        spec, out, launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]), observer=observer
    )
    # the disk is the host's problem, not the policy's: the job goes elsewhere
    assert outcome.status is JobStatus.HOST_ERROR, outcome.message
    assert "disk is full" in outcome.message
    report = json.loads((out / REPORT_FILE).read_text())
    assert report["status"] == "host_error"
    assert report["self_test"] is not None and report["self_test"]["passed"], report
    assert JobStatus.SELF_TEST in observer.statuses
    assert not (out / RESERVE_FILE).exists()
    with contextlib.suppress(FileNotFoundError):
        (small_disk / "filler").unlink()
