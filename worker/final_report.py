"""A job's final report, kept on the robot PC until the server has acknowledged it.

A job that ran must not be lost because the server (or this worker) went away at its
end. Before the worker sends anything of a job's end, it writes what it will send to
``final_report.json`` in the job's folder (durably: a temporary file, fsync, rename,
fsync of the folder). The folder, with the job's output files, stays until the server
has acknowledged every file, the self-test and the final state. A worker that restarts
finds the report of the job the server still counts as its own and sends it again,
instead of handing the job back as a host error.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

FINAL_REPORT_FILE = "final_report.json"


@dataclass
class FinalReport:
    job_id: int
    attempt: int
    #: the states the job went through before its end (``running``, ``self_test``)
    states: list[str]
    #: the final state to report (``succeeded``, ``failed``, ``host_error``, ...)
    state: str
    message: str | None
    commit: str | None
    results: dict[str, Any] | None
    #: ``{"passed": bool, "summary": str, "checks": [...]}`` when the self-test ran
    self_test: dict[str, Any] | None
    #: the job's output files, each uploaded as an artifact
    out_dir: str | None
    #: the server recorded the self-test (it is not sent twice)
    self_test_delivered: bool = False

    def save(self, job_dir: Path) -> Path:
        """Write durably to ``job_dir``; returns the file's path."""
        job_dir.mkdir(parents=True, exist_ok=True)
        path = job_dir / FINAL_REPORT_FILE
        tmp = path.with_name(f".{FINAL_REPORT_FILE}.tmp")
        with tmp.open("w", encoding="utf-8") as handle:
            json.dump(asdict(self), handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        folder = os.open(job_dir, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
        return path

    @classmethod
    def load(cls, path: Path) -> FinalReport | None:
        """The report in ``path``; None when there is none or it cannot be read."""
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
            return cls(**document)
        except (OSError, ValueError, TypeError):
            return None


def find_pending(work_dir: Path, job_id: int) -> tuple[Path, FinalReport] | None:
    """The job folder and unsent final report of ``job_id`` (its newest attempt)."""
    found: list[tuple[int, Path, FinalReport]] = []
    for job_dir in work_dir.glob(f"job-{job_id}-attempt-*"):
        report = FinalReport.load(job_dir / FINAL_REPORT_FILE)
        if report is not None and report.job_id == job_id:
            found.append((report.attempt, job_dir, report))
    if not found:
        return None
    _, job_dir, report = max(found, key=lambda item: item[0])
    return job_dir, report
