"""Claiming a job the broker handed over: the claim says what to run, or that the job
is not this robot's to run (any more).

A claim is retried under the worker's retry policy (``delivery.py``) while the server is
unreachable. A retried claim that gets 409 may be the answer to our own first try,
whose answer was lost: the heartbeat says whether the server counts the job as ours,
and then it is handed back (a host error, retried elsewhere), as nothing ran.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import JobClaimed

from .delivery import deliver

log = logging.getLogger(__name__)


def claim_job(
    client: RobotClient,
    job_id: int,
    robot: str,
    patience_s: float,
    current_job: Callable[[], int | None],
    report_patience_s: float,
) -> JobClaimed | None:
    """Claim ``job_id``; None when the server refused it or could not be reached.

    ``current_job`` asks the server (a heartbeat) which job it counts as this robot's.
    """
    context = f"job={job_id} robot={robot}"
    tries = 0

    def claim() -> JobClaimed:
        nonlocal tries
        tries += 1
        return client.claim_job(job_id)

    result = deliver("claim", claim, patience_s, context)
    if not isinstance(result, ApiError):
        log.info(
            "event=claimed job=%s robot=%s attempt=%d task=%s repository=%s ref=%s",
            result.id,
            robot,
            result.attempt,
            result.task,
            result.repository,
            result.ref,
        )
        return result
    if result.status_code != 409:
        log.error("event=claim_failed %s error=%r", context, str(result))
        return None
    # a try before this one got no answer: it may have claimed the job
    if tries > 1 and current_job() == job_id:
        log.warning("event=claim_answer_lost %s", context)
        deliver(
            "state_host_error",
            functools.partial(
                client.report_state,
                job_id,
                JobStatus.HOST_ERROR,
                "the answer to the worker's claim was lost",
            ),
            report_patience_s,
            context,
        )
        return None
    log.info("event=claim_refused %s detail=%r", context, result.detail)
    return None
