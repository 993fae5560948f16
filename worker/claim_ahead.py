"""Claim ahead, the worker's side: the job this robot runs next is claimed while the
current one ends, prepared and its policy started, so that the robot goes from one
job's end to the next job's first action without waiting (the server's side:
``server/claim_ahead.py``).

::

    job N's last episode makes its first progress report (fast clock), and its episodes
    end (both clocks; on the realtime clock only then: nothing else runs in the loop's
    process during a realtime episode), unless a job is ahead already
      -> POST /internal/robots/NAME/claim-next      -> job N+1 (preparing), or none
      -> JobAhead(N+1): a thread runs it like any job: fetch, build (the build cache;
         in the background, like a prefetch), policy started in its sandbox; then it
         waits (await_robot)
    job N's end sent (report.json included)
      -> heartbeat: does the server count N+1 as this robot's job now?
         yes: N+1 goes on with the robot: episodes, self-test, its own end
         no (drained, deactivated by N's self-test, cancelled): its policy is stopped
              and nothing of it is sent (the server gave it back to the queue)

Only one job is ahead at a time; N+1 claims N+2 the same way. A job ahead that ends by
itself first (its build failed, its user cancelled it) reports that end at once.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from trifinger_cluster.policy_interface.protocol.names import ClockMode
from trifinger_cluster.policy_interface.protocol.robot_api import JobClaimed

from .process_tree import thread_children, to_foreground

log = logging.getLogger(__name__)

#: how often a job waiting for the robot looks for its cancel
_WAIT_POLL_S = 0.05


def claims_during_last_episode(clock: ClockMode) -> bool:
    """When a job claims its follower: at its last episode's first progress report on
    the fast clock (after the first steps, so that the follower's preparation does not
    contend with the episode's start), and again once its episodes are over; on the
    realtime clock only then, so that the follower's preparation (Python threads of the
    loop's process) never contends with a realtime episode for the interpreter."""
    return clock is ClockMode.FAST


class JobAhead:
    """A job claimed ahead, run in a thread of its own by ``run(claim, await_robot)``;
    it may move the robot only after :meth:`hand_over` said so."""

    def __init__(
        self,
        claim: JobClaimed,
        run: Callable[[JobAhead], object],
        should_stop: Callable[[], bool],
    ) -> None:
        self.claim = claim
        self.should_stop = should_stop
        self._run = run
        self._decided = threading.Event()
        self._handed_over = False
        self._tid: int | None = None
        self._thread = threading.Thread(
            target=self._main, name=f"trifinger-job-{claim.id}", daemon=True
        )

    def _main(self) -> None:
        self._tid = threading.get_native_id()
        self._run(self)

    @property
    def decided(self) -> bool:
        return self._decided.is_set()

    @property
    def handed_over(self) -> bool:
        return self._decided.is_set() and self._handed_over

    def start(self) -> None:
        self._thread.start()

    def await_robot(self) -> bool:
        """The job's runner, its policy ready: blocks until the robot is handed over
        (True) or not (False: handed back, or the job was cancelled meanwhile)."""
        while not self._decided.wait(_WAIT_POLL_S):
            if self.should_stop():
                return False
        return self._handed_over

    def hand_over(self, handed_over: bool) -> None:
        """From the thread that ran the robot's previous job, once its end was sent. A
        build of this job still under way in the background goes on at normal priority:
        the robot waits for it now."""
        if handed_over and self._tid is not None:
            for child in thread_children(self._tid):
                to_foreground(child)
        self._handed_over = handed_over
        self._decided.set()
        log.info(
            "event=%s job=%s",
            "robot_handed_over" if handed_over else "robot_not_handed_over",
            self.claim.id,
        )

    def join(self) -> None:
        self._thread.join()
