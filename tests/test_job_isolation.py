"""Jobs on one host cannot touch each other: two robot workers (two ``trifinger-worker
run-job`` processes, as ``trifinger-cluster up --robots 2`` runs them) each run a job at
the same time. One fork-bombs and plants keys in its uid's keyrings; the other, while the
bomb is at its limit, must start processes, find none of the keys, and succeed.

Each job runs as a uid leased for it from the configured range; the test tells them apart
by that uid (the owner of the job's workspace) and counts only their own processes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import (
    KEYRING_CODE,
    job_uid,
    mounts_under,
    policy_repo,
    read_text,
    reports,
    sees_user_key,
    uid_pids,
    wait_until,
)
from suite_report import missing_on_host

from trifinger_cluster.worker.job_limits import JobLimitConfig, JobLimitsUnavailable, startup_check
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable
from trifinger_cluster.worker.sandbox_identity import UidPool

try:
    Sandbox().probe()
    startup_check(JobLimitConfig(), Path("/tmp"))
except (SandboxUnavailable, JobLimitsUnavailable) as error:  # pragma: no cover - host
    pytest.skip(missing_on_host(f"the sandbox or per-job limits: {error}"), allow_module_level=True)
if os.uname().machine != "x86_64":  # pragma: no cover - the keyring code's syscall numbers
    pytest.skip("keyring probes use x86_64 syscall numbers", allow_module_level=True)

CLI = Path(sys.executable).with_name("trifinger-worker")
MAX_PROCESSES = 32
BOMB_S = 30.0

#: job 1: keys in its user keyring and its persistent keyring, then a fork bomb that
#: holds the job's process limit for BOMB_S seconds
PLANT_AND_BOMB = """
data = SECRET.encode()
report(
    uid=os.getuid(),
    user_key=add_key("k", data, USER_KEYRING),
    persistent_key=add_key("kp", data, persistent_keyring()),
)
parent = os.getpid()
deadline = time.monotonic() + BOMB_S
while time.monotonic() < deadline:
    try:
        os.fork()
    except OSError:
        time.sleep(0.01)
if os.getpid() != parent:
    os._exit(0)
raise RuntimeError("the bomb is over")
"""

#: job 2: processes of its own and no trace of job 1's keys
LOOK = """
at = time.time()
keys = {
    "request_key": request_key("k"),
    "search_user": search_key(USER_KEYRING, "k"),
    "search_persistent": search_key(persistent_keyring(), "kp"),
}
pids = []
for _ in range(8):
    pid = os.fork()
    if pid == 0:
        time.sleep(0.5)
        os._exit(7)
    pids.append(pid)
children = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in pids]
report(uid=os.getuid(), at=at, keys=keys, children=children)
if any(value > 0 for value in keys.values()):
    raise RuntimeError(f"ISOLATION BREACH: found the other job's keys {keys}")
"""


def _worker(repo_url: str, job_dir: Path, work_dir: Path) -> subprocess.Popen[str]:
    """A robot worker running one job of ``repo_url`` on the fast clock."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRIFINGER_WORKER_")}
    env.update(
        {
            "TRIFINGER_WORKER_WORK_DIR": str(work_dir),
            "TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": "true",
            "TRIFINGER_WORKER_SANDBOX_MAX_PROCESSES": str(MAX_PROCESSES),
            "TRIFINGER_WORKER_STARTUP_TIMEOUT_S": "120",
            "TRIFINGER_WORKER_JOB_WALL_TIME_S": "300",
            "NO_COLOR": "1",
        }
    )
    return subprocess.Popen(
        [
            str(CLI),
            "run-job",
            "--repo",
            repo_url,
            "--ref",
            "main",
            "--task",
            "push",
            "--clock",
            "fast",
            "--episodes",
            "1",
            "--episode-length",
            "10",
            "--job-dir",
            str(job_dir),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


class BombWatch:
    """When job 1's own processes (its uid's) stood at half its process limit or more."""

    def __init__(self, job_dir: Path) -> None:
        self.job_dir = job_dir
        self.uid: int | None = None
        self.peak = 0
        self.first: float | None = None
        self.last: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.uid = self.uid or job_uid(self.job_dir)
            if self.uid is not None:
                n = len(uid_pids(self.uid))
                self.peak = max(self.peak, n)
                if n >= MAX_PROCESSES // 2:
                    now = time.time()
                    self.first = self.first or now
                    self.last = now
            time.sleep(0.02)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _outcome(job_dir: Path) -> dict[str, Any]:
    report: dict[str, Any] = json.loads((job_dir / "output" / "report.json").read_text())
    return report


def _report(job_dir: Path) -> dict[str, Any]:
    found = reports(job_dir / "output")
    assert found, read_text(job_dir / "output", "user_stderr.txt")
    return found[-1]


def _pids_of(uid: int, job_dir: Path) -> list[int]:
    """Processes of ``uid`` that belong to the job in ``job_dir`` (its sandbox's python
    runs from the job's folder), or that cannot be told apart (counted, to be safe)."""
    mine = []
    for pid in uid_pids(uid):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue  # gone
        if not command or str(job_dir).encode() in command:
            mine.append(pid)
    return mine


@pytest.mark.timeout(400)
def test_concurrent_jobs_have_their_own_processes_and_keyrings(tmp_path: Path) -> None:
    secret = f"secret-{uuid.uuid4().hex}"
    bomber = policy_repo(
        tmp_path / "bomber",
        init=PLANT_AND_BOMB,
        extra=KEYRING_CODE + f"\nSECRET = {secret!r}\nBOMB_S = {BOMB_S}",
    )
    looker = policy_repo(tmp_path / "looker", init=LOOK, extra=KEYRING_CODE)
    work = tmp_path / "work"
    work.mkdir(mode=0o700)
    job1, job2 = work / "job-1", work / "job-2"

    first = _worker(bomber.url, job1, work)
    watch = BombWatch(job1)
    second = None
    try:
        assert wait_until(lambda: watch.first is not None, 90), (
            "job 1's bomb never reached half its limit",
            watch.peak,
        )
        second = _worker(looker.url, job2, work)
        out2, _ = second.communicate(timeout=300)
        out1, _ = first.communicate(timeout=300)
    finally:
        watch.stop()
        for proc in (first, second):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()

    # job 2 ran beside the bomb, with processes and keyrings of its own, and succeeded
    assert second.returncode == 0, out2
    looked = _report(job2)
    assert watch.first is not None and watch.last is not None
    assert watch.first <= looked["at"] <= watch.last, (watch.first, looked["at"], watch.last)
    assert looked["children"] == [7] * 8, looked
    assert all(value < 0 for value in looked["keys"].values()), looked  # -ENOKEY
    assert _outcome(job2)["status"] == "succeeded"

    # job 1 planted its keys, was bounded by its own limit and ended failed naming it
    planted = reports(job1 / "output")[0]
    assert planted["user_key"] > 0 and planted["persistent_key"] > 0, planted
    assert planted["uid"] == watch.uid != looked["uid"]
    assert MAX_PROCESSES // 2 <= watch.peak <= MAX_PROCESSES, watch.peak
    assert first.returncode == 1, out1
    report1 = _outcome(job1)
    assert report1["status"] == "failed"
    assert (
        f"process limit {MAX_PROCESSES} exceeded by the job's processes" in (report1["message"])
    ), report1["message"]

    # afterwards: nothing of job 1 is left, and neither are its keys
    uid = watch.uid
    assert uid is not None
    # (only job 1's own: once its lease is back, a job of another session may take the uid)
    assert wait_until(lambda: not _pids_of(uid, job1), 10), _pids_of(uid, job1)
    assert not mounts_under(work), mounts_under(work)
    free = UidPool(uid, 1).free_uids()
    try:
        if free:  # no job of another session leased the uid since
            assert not sees_user_key(uid, "k")
            assert not sees_user_key(uid, "kp")
    finally:
        for _, fd in free:
            os.close(fd)
