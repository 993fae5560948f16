"""Prefetch: while the robot runs a job, fetch and build the jobs it is expected to run
next, so that they start from the build cache (build_cache.py) when they come.

::

    job N's first episode starts      -> Prefetcher.kick()   (prefetch: a worker setting)
      GET /internal/robots/NAME/next  -> the jobs the scheduler would give this robot next
      for each: commit (git ls-remote) already in the cache?  -> skip
                still expected (asked again)?                 -> else skip: claimed elsewhere
                python -m trifinger_cluster.worker.prefetch   (SCHED_IDLE, off the loop's CPU)
                  -> repository_job.prebuild: its own sandbox uid, cgroup and workspace;
                     fetch, venv, build, kept in the cache, workspace gone
    job N+1 claimed                   -> Prefetcher.wait_for(N+1): a build of it under way
                                         is finished first (the robot is free by then)

Speculative: nothing is reserved. A job another robot claims first leaves its build in
the cache (used if it comes again, else evicted). The build runs in its own process,
not a thread of the worker: a thread at idle priority would hold the worker's GIL
while starved and stall the control loop (priority inversion). Everything that process
starts (git, pip, setup.py) inherits its idle priority and CPUs.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.robot_api import ExpectedJob
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_repository_url,
)

from .build import PIP_FLAGS, in_background
from .build_cache import build_key
from .fetch import FetchError, resolve_commit
from .process_tree import to_foreground
from .runtime import PolicyRuntime
from .settings import WorkerSettings

log = logging.getLogger(__name__)

#: jobs looked ahead: with several robots, the first expected job may go to another
LOOK_AHEAD = 2


class Prefetcher:
    """One robot's prefetch: at most one prefetch round at a time, in a thread that
    only waits (for the API and for the build process)."""

    def __init__(
        self, client: RobotClient, settings: WorkerSettings, robot: Callable[[], str]
    ) -> None:
        self.client = client
        self.settings = settings
        self.robot = robot
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        #: the job being built now, and its build process
        self._building: int | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._done = threading.Condition(self._lock)
        #: what each prefetch came to, by job id (tests and logs)
        self.results: dict[int, str] = {}
        # now, before any job: reading the runtime's metadata is ~0.1 s of Python that
        # would contend for the GIL with a running control loop
        self._runtime = PolicyRuntime.current().identity() if self.enabled else ""

    @property
    def enabled(self) -> bool:
        return self.settings.prefetch and self.settings.build_cache() is not None

    def kick(self, current_job: int | None = None) -> None:
        """Start a prefetch round, unless one is under way or prefetch is off."""
        if not self.enabled:
            return
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._thread = threading.Thread(
                target=self._round, args=(current_job,), name="trifinger-prefetch", daemon=True
            )
            self._thread.start()

    def wait_for(self, job_id: int, timeout_s: float) -> None:
        """Return when no build of ``job_id`` is under way (at most ``timeout_s``). The
        robot waits for that build now: it goes on at normal priority."""
        deadline = time.monotonic() + timeout_s
        with self._done:
            if self._building == job_id and self._process is not None:
                log.info("event=prefetch_awaited job=%s", job_id)
                to_foreground(self._process.pid)
            while self._building == job_id and time.monotonic() < deadline:
                self._done.wait(timeout=max(0.0, deadline - time.monotonic()))

    def join(self, timeout_s: float | None = None) -> None:
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)

    def _expected(self) -> list[ExpectedJob]:
        try:
            return list(self.client.expected_jobs(self.robot(), LOOK_AHEAD).jobs)
        except (ApiError, OSError) as error:
            log.info("event=prefetch_skipped reason=api error=%r", str(error))
            return []
        except Exception as error:  # the transport's errors (httpx): a prefetch is optional
            log.info("event=prefetch_skipped reason=api error=%r", str(error))
            return []

    def _cached(self, job: ExpectedJob) -> bool:
        """Whether the build cache holds the commit ``job``'s ref names now."""
        cache = self.settings.build_cache()
        policy = self.settings.repository_policy()
        try:
            url = check_repository_url(job.repository, policy)
            commit = resolve_commit(url, job.ref, policy)
        except (FetchError, RepositoryUrlError):
            return False  # the build's fetch says what is wrong
        key = None if commit is None else build_key(url, commit, self._runtime, PIP_FLAGS, False)
        return cache is not None and key is not None and cache.contains(key)

    def _round(self, current_job: int | None) -> None:
        for job in self._expected():
            if job.id == current_job:
                continue
            if self._cached(job):
                self.results[job.id] = "already"
                continue
            # asked again right before the build: a job claimed meanwhile is not built
            if job.id not in {j.id for j in self._expected()}:
                self.results[job.id] = "skipped: claimed elsewhere"
                log.info("event=prefetch_skipped job=%s reason=claimed_elsewhere", job.id)
                continue
            self.results[job.id] = self._build(job)

    def _build(self, job: ExpectedJob) -> str:
        job_dir = self.settings.work_dir / f"prefetch-{job.id}"
        shutil.rmtree(job_dir, ignore_errors=True)  # left by a worker that died
        order = {
            "settings": json.loads(self.settings.model_dump_json(exclude={"robot_token"})),
            "repository": job.repository,
            "ref": job.ref,
            "task": str(job.task),
            "job_dir": str(job_dir),
        }
        started = time.monotonic()
        with self._lock:
            self._building = job.id
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                preexec_fn=in_background() if self.settings.prefetch_priority == "idle" else None,
            )
        try:
            out, _ = self._process.communicate(json.dumps(order).encode())
            lines = out.decode(errors="replace").strip().splitlines()
            result = lines[-1] if lines else f"failed: prefetch exited {self._process.returncode}"
        finally:
            with self._done:
                self._building = None
                self._process = None
                self._done.notify_all()
        log.info(
            "event=prefetched job=%s result=%r duration_s=%.2f",
            job.id,
            result,
            time.monotonic() - started,
        )
        return result


def _prebuild_main() -> int:
    """The prefetch process: one order as JSON on stdin, what became of it on stdout."""
    from trifinger_cluster.policy_interface.tasks import get_task

    from .job_types import JobOrder
    from .repository_job import RepositoryJobRequest, prebuild

    logging.basicConfig(level=logging.WARNING)
    order = json.loads(sys.stdin.read())
    settings = WorkerSettings.model_validate(order["settings"])
    request = RepositoryJobRequest(
        order["repository"],
        order["ref"],
        JobOrder(task=get_task(order["task"]), robot_id=0, n_episodes=1),
    )
    print(prebuild(request, Path(order["job_dir"]), settings), flush=True)
    return 0


if __name__ == "__main__":
    os.umask(0o077)
    sys.exit(_prebuild_main())
