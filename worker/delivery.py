"""The worker's one retry policy: every call to the server is tried again here, and only here.

:class:`~trifinger_cluster.client.robot_client.RobotClient` sends each request once
(its ``HttpClient`` has ``NO_RETRY``); :func:`deliver` is the one level that tries again:

- a transient failure (no answer, or a 5xx) is retried with backoff, 1 s doubling up
  to ``REPORT_RETRY_MAX_WAIT_S``, while the next try still starts within the call's
  patience; past it the last error is returned;
- a refusal (any 4xx) is returned at once: repeating it would get the same answer;
- ``stop`` (an event) ends the waiting early, returning the last error;
- an answer from the server to any call of this process (a heartbeat, another report)
  ends every wait at once: the server is back, so nothing waits out its backoff (up to
  ``REPORT_RETRY_MAX_WAIT_S``) before the job, or the robot's next claim, goes on.

The patience is the caller's, from :class:`~.settings.WorkerSettings`:
``report_patience_s`` for what must reach the server (a job's states, episode summaries,
files, self-test and final state: an API outage up to this long loses nothing),
``live_report_patience_s`` for what may be dropped (step progress, log lines),
``claim_patience_s`` for a claim and ``control_report_patience_s`` for a stale job or a
command's answer. Heartbeats are not retried at all: one try, bounded by
``heartbeat_timeout_s``, and the next beat is the retry (``heartbeat.py``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from tenacity import (
    RetryCallState,
    Retrying,
    retry_if_exception,
    stop_before_delay,
    wait_exponential,
)

from trifinger_cluster.client.http import ApiError, ServerUnreachable

log = logging.getLogger(__name__)

#: The longest wait between two tries: short, so that the job goes on soon after the
#: server is back.
REPORT_RETRY_MAX_WAIT_S = 10.0

#: How often a wait between tries looks at its ``stop`` event: a wait sleeps on the
#: server's answers (:class:`_ServerAnswers`), and Python cannot wait on two events.
STOP_LOOK_S = 0.1

T = TypeVar("T")


class _ServerAnswers:
    """Counts the server's answers in this process, and wakes the waits between tries."""

    def __init__(self) -> None:
        self._answered = threading.Condition()
        self._count = 0

    def mark(self) -> None:
        with self._answered:
            self._count += 1
            self._answered.notify_all()

    def count(self) -> int:
        with self._answered:
            return self._count

    def wait(self, seconds: float, stop: threading.Event | None, since: int) -> bool:
        """Sleep ``seconds``, or less once the server has answered anyone since the
        count was ``since`` (taken when the failed try began: an answer during that try
        counts too); True if ``stop`` was set meanwhile."""
        deadline = time.monotonic() + seconds
        with self._answered:
            while self._count == since:
                if stop is not None and stop.is_set():
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._answered.wait(left if stop is None else min(left, STOP_LOOK_S))
        return stop is not None and stop.is_set()


_server_answers = _ServerAnswers()


def server_answered() -> None:
    """The server answered a call of this process, or refused it (a 4xx): it is back,
    so the calls waiting to try again do so now. (Not on a 5xx: the waits would wake
    each other into a server that fails.)"""
    _server_answers.mark()


def is_transient(error: BaseException) -> bool:
    """Worth trying again: no answer, or the server failed (5xx)."""
    return isinstance(error, ApiError) and (
        isinstance(error, ServerUnreachable) or error.status_code >= 500
    )


def is_lost_job(error: ApiError) -> bool:
    """The server says the job is no longer this robot's to run (reaped, re-queued)."""
    return error.status_code in (404, 409)


class _Stopped(Exception):
    """``stop`` was set while waiting for the next try."""


def deliver(
    what: str,
    call: Callable[[], T],
    patience_s: float,
    context: str,
    stop: threading.Event | None = None,
) -> T | ApiError:
    """Call ``call`` under the retry policy above; returns its result, or the last
    :class:`ApiError` (a refusal at once, or a transient failure past the patience)."""

    answers_before_try = _server_answers.count()

    def sleep(seconds: float) -> None:
        if _server_answers.wait(seconds, stop, answers_before_try):
            raise _Stopped

    def before_sleep(state: RetryCallState) -> None:
        error = state.outcome.exception() if state.outcome is not None else None
        wait = state.next_action.sleep if state.next_action is not None else 0.0
        log.info(
            "event=report_retry what=%s %s wait_s=%.0f error=%r", what, context, wait, str(error)
        )

    retrying = Retrying(
        retry=retry_if_exception(is_transient),
        wait=wait_exponential(multiplier=1.0, min=1.0, max=REPORT_RETRY_MAX_WAIT_S),
        stop=stop_before_delay(patience_s),
        sleep=sleep,
        before_sleep=before_sleep,
        reraise=True,
    )
    last: ApiError | None = None

    def attempt() -> T:
        nonlocal last, answers_before_try
        answers_before_try = _server_answers.count()
        try:
            result = call()
        except ApiError as error:
            last = error
            if not is_transient(error):
                server_answered()
            raise
        server_answered()
        return result

    try:
        return retrying(attempt)
    except ApiError as error:
        if is_transient(error):
            log.warning("event=report_failed what=%s %s error=%r", what, context, str(error))
        else:  # the caller decides whether a refusal matters (a claim's 409 does not)
            log.info("event=report_refused what=%s %s error=%r", what, context, str(error))
        return error
    except _Stopped:
        assert last is not None  # only a failed try is followed by a wait
        log.warning("event=report_failed what=%s %s error=%r", what, context, str(last))
        return last
