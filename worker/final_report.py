"""A job's final report, kept on the robot PC until the server has acknowledged it.

A job that ran must not be lost because the server (or this worker) went away at its
end. Before the worker sends anything of a job's end, it writes what it will send to
``final_report.json`` in the job's folder (durably: a temporary file, fsync, rename,
fsync of the folder). The folder, with the job's output files, stays until the server
has acknowledged every file, the self-test and the final state. A worker that restarts
finds the report of the job the server still counts as its own and sends it again,
instead of handing the job back as a host error.

The report is made from the runner's :class:`~.job.JobOutcome` alone; the file is read
back only by a restarted worker.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .job_types import JobOutcome
from .results import json_safe

FINAL_REPORT_FILE = "final_report.json"


#: The server keeps at most this many characters of a message or a self-test summary.
MAX_TEXT = 20_000


@dataclass(frozen=True)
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
    #: the folder of the job's output files
    out_dir: str | None
    #: the server recorded the self-test (it is not sent twice)
    self_test_delivered: bool = False
    #: the names of the output files in ``out_dir``, each uploaded as an artifact
    files: list[str] = field(default_factory=list)

    @classmethod
    def of_outcome(
        cls,
        job_id: int,
        attempt: int,
        status: JobStatus,
        message: str,
        outcome: JobOutcome | None,
        states: Sequence[str],
    ) -> FinalReport:
        """What to send of a job that ended ``status``: ``outcome`` is None when the
        runner itself crashed (nothing but the state to report)."""
        report = cls(
            job_id=job_id,
            attempt=attempt,
            states=[str(state) for state in states],
            state=status.value,
            message=message[:MAX_TEXT] or None,
            commit=None,
            results=None,
            self_test=None,
            out_dir=None,
        )
        if outcome is None:
            return report
        self_test = outcome.self_test
        return dataclasses.replace(
            report,
            commit=outcome.commit,
            results=None if outcome.aggregate is None else json_safe(dict(outcome.aggregate)),
            self_test=None
            if self_test is None
            else {
                "passed": bool(self_test.get("passed")),
                "summary": str(self_test.get("summary", ""))[:MAX_TEXT],
                "checks": json_safe(list(self_test.get("checks", []))),
            },
            out_dir=str(outcome.out_dir),
            files=list(outcome.files),
        )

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
