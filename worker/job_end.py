"""The end of a job on the server: its final report kept on this PC, then sent until
acknowledged (``final_report.py`` says why).

Order: the live states the server has not acknowledged (again), every output file, the
self-test, the final state with commit and results. Safe to repeat: uploads replace,
a state report is idempotent, and a self-test already recorded is not sent twice.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import shutil
from pathlib import Path

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .delivery import deliver, is_lost_job, is_transient
from .final_report import FinalReport

log = logging.getLogger(__name__)


class JobEndSender:
    """Keeps and sends final reports of one robot, each call under ``patience_s``."""

    def __init__(self, client: RobotClient, robot: str, patience_s: float) -> None:
        self.client = client
        self.robot = robot
        self.patience_s = patience_s

    def _context(self, job_id: int) -> str:
        return f"job={job_id} robot={self.robot}"

    def keep(self, report: FinalReport, job_dir: Path) -> None:
        """Write ``report`` durably into ``job_dir``; a full disk is logged, and the
        report is sent from memory all the same."""
        try:
            report.save(job_dir)
            log.info("event=final_report_kept %s", self._context(report.job_id))
        except OSError as error:
            log.error(
                "event=final_report_not_kept %s error=%r", self._context(report.job_id), str(error)
            )

    def send(self, report: FinalReport, job_dir: Path) -> None:
        """Send ``report`` until the server has acknowledged all of it; then the job's
        folder goes."""
        context = self._context(report.job_id)
        for state in report.states:
            # The states the job went through, again: the server takes only the moves
            # of its state machine, and one it already has is a no-op. A refusal (it is
            # further on already) is no reason to stop.
            deliver(
                f"state_{state}",
                functools.partial(self.client.report_state, report.job_id, JobStatus(state)),
                self.patience_s,
                context,
            )
        uploaded_all = self._upload_files(report)
        self_test = report.self_test
        if self_test is not None and not report.self_test_delivered:
            sent = deliver(
                "self_test",
                functools.partial(
                    self.client.report_self_test,
                    bool(self_test["passed"]),
                    str(self_test["summary"]),
                    list(self_test["checks"]),
                    job_id=report.job_id,
                ),
                self.patience_s,
                context,
            )
            if not isinstance(sent, ApiError):
                report = dataclasses.replace(report, self_test_delivered=True)
                self.keep(report, job_dir)
            log.info("event=self_test %s passed=%s", context, self_test["passed"])
        final = JobStatus(report.state)
        result = deliver(
            f"state_{final}",
            functools.partial(
                self.client.report_state,
                report.job_id,
                final,
                report.message,
                report.commit,
                report.results,
            ),
            self.patience_s,
            context,
        )
        if isinstance(result, ApiError):
            log.error("event=final_state_lost %s state=%s error=%r", context, final, str(result))
        else:
            log.info("event=job_done %s state=%s commit=%s", context, final, report.commit)
        if uploaded_all and not isinstance(result, ApiError):
            shutil.rmtree(job_dir, ignore_errors=True)
        elif isinstance(result, ApiError) and is_lost_job(result):
            # the server has moved on (the job was retried elsewhere): nothing to resend
            shutil.rmtree(job_dir, ignore_errors=True)
        else:
            log.warning("event=final_report_kept %s folder=%s", context, job_dir)

    def _upload_files(self, report: FinalReport) -> bool:
        """Upload each of the report's files; True unless one failed in a way worth
        resending (the server was unreachable or failed)."""
        if report.out_dir is None:
            return True
        context = self._context(report.job_id)
        out_dir = Path(report.out_dir)
        ok = True
        for name in report.files:
            path = out_dir / name
            if not path.is_file():  # e.g. a plot that could not be drawn
                continue
            result = deliver(
                f"artifact_{name}",
                functools.partial(self.client.upload_artifact, report.job_id, report.attempt, path),
                self.patience_s,
                context,
            )
            if isinstance(result, ApiError):
                # a refusal (422, 409) will be refused again: resending at every start
                # would keep the folder forever
                ok = ok and not is_transient(result)
                log.error("event=artifact_lost %s name=%s error=%r", context, name, str(result))
            else:
                log.info(
                    "event=artifact_uploaded %s name=%s size=%d sha256=%s",
                    context,
                    result.name,
                    result.size,
                    result.sha256,
                )
        return ok
