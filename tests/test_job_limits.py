"""Limits per job, not per process: memory, processes, disk bytes, inodes and CPU are
bounded for all of a job's processes and all its writable places together, with the
kernel's per-group accounting (cgroups) and a capped workspace (tmpfs).

The three reproductions of the issue run as submitted jobs (``run_repository_job``, real
bwrap, real cgroups, a simulated robot), scaled down to fit a CI box: each checks the
host's MemAvailable and free disk while the job ran, the job's message, and that
nothing of the job (process, mount, cgroup) is left after it.
The mechanisms underneath are tested directly: the kernel memory of files charged to
the job, stale groups and mounts of a dead worker, the start-up check, the uid pool.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import (
    HostSampler,
    host_disk_bytes,
    mounts_under,
    policy_repo,
    read_text,
    reports,
    run_repo,
    uid_pids,
    wait_until,
)
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.worker import cgroups, job_limits
from trifinger_cluster.worker.cgroups import CgroupLimits, CgroupsUnavailable, JobCgroup
from trifinger_cluster.worker.job import JobOutcome
from trifinger_cluster.worker.job_limits import (
    JobLimitConfig,
    JobLimits,
    JobLimitsUnavailable,
    format_bytes,
    startup_check,
    sweep_stale,
)
from trifinger_cluster.worker.repository_job import check_worker_host
from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec, SandboxUnavailable
from trifinger_cluster.worker.sandbox_identity import UidPool, clear_keyrings
from trifinger_cluster.worker.settings import WorkerSettings
from trifinger_cluster.worker.workspace import mounts_with_source

try:
    Sandbox().probe()
    startup_check(JobLimitConfig(), Path("/tmp"))
except (SandboxUnavailable, JobLimitsUnavailable) as error:  # pragma: no cover - host
    pytest.skip(missing_on_host(f"the sandbox or per-job limits: {error}"), allow_module_level=True)

MiB = 1024**2
GiB = 1024**3
VENV = Path(sys.prefix)
#: how long the worker's start-up check, or its sweep of what a dead worker left (a
#: process that sleeps 1000 s among it), may take here: a wide margin for a loaded
#: machine; the property is that they finish and leave nothing, not how fast
FINISHES_WITHIN_S = 20.0


def _report(outcome: JobOutcome) -> dict[str, Any]:
    found = reports(outcome.out_dir)
    assert found, "no REPORT line:\n" + read_text(outcome.out_dir, "user_stderr.txt")
    return found[-1]


def _assert_clean_after(job_dir: Path, host: HostSampler) -> None:
    """No process, mount or cgroup of the job is left, and its workspace is gone."""
    assert not mounts_under(job_dir), mounts_under(job_dir)
    assert not (job_dir / "sandbox").exists()
    assert len(host.uids) == 1, host.uids  # the sampler saw the job's uid
    (uid,) = host.uids
    if _leased(uid):
        return  # a job of another session on this host runs as it now
    assert not uid_pids(uid), uid_pids(uid)
    name = f"{job_limits.GROUP_PREFIX}{uid}"
    groups = [c.parent / name for c in cgroups.find_controllers().values()]
    assert not any(g.exists() for g in groups), groups


def _leased(uid: int) -> bool:
    """Somebody holds this uid's lease (a concurrent job of another session)."""
    free = UidPool(uid, 1).free_uids()
    for _, fd in free:
        os.close(fd)
    return not free


def _report_json(outcome: JobOutcome) -> dict[str, Any]:
    report: dict[str, Any] = json.loads((outcome.out_dir / "report.json").read_text())
    assert report["status"] == outcome.status.value
    assert report["message"] == outcome.message
    return report


# -- 1. three forked children that each touch more than a third of the limit ---------------

CHILDREN = """
pids = []
for _ in range(3):
    pid = os.fork()
    if pid == 0:
        block = bytearray(CHILD_BYTES)
        block[::4096] = b"\\1" * len(range(0, CHILD_BYTES, 4096))  # touch every page
        time.sleep(3)  # all three hold their memory at the same time
        os._exit(0)
    pids.append(pid)
codes = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in pids]
report(children=codes)
raise RuntimeError(f"children ended with {codes}")
"""


@pytest.mark.timeout(240)
def test_three_children_over_the_memory_limit_fail_the_job(tmp_path: Path) -> None:
    # RLIMIT_AS (4 GiB per process) lets each child through; 3 x 900 MiB is 2.6 GiB
    limit, child = 1 * GiB, 900 * MiB
    repo = policy_repo(tmp_path / "repo", init=CHILDREN, extra=f"CHILD_BYTES = {child}")
    job_dir = tmp_path / "work" / "job"
    with HostSampler(tmp_path, job_dir) as host:
        outcome = run_repo(repo.url, job_dir, sandbox_memory_bytes=limit)
    assert outcome.status is JobStatus.FAILED, outcome.message
    assert "memory limit 1 GiB exceeded by the job's processes" in outcome.message
    report = _report_json(outcome)
    assert report["self_test"] is None  # it failed while starting: the robot never moved
    codes = _report(outcome)["children"]
    assert -signal.SIGKILL in codes, codes  # the kernel's OOM killer, inside the job's group
    # the host gave the job at most its limit (plus noise of other processes on the host)
    assert host.mem_drop < limit + 768 * MiB, format_bytes(host.mem_drop)
    # its memory is given back: none of its processes and no cgroup of it is left (the
    # host's MemAvailable afterwards would also count whatever else runs on the host)
    _assert_clean_after(job_dir, host)


# -- 2. 300,000 empty files in the private /tmp --------------------------------------------

FILES = """
made, error = 0, None
try:
    while made < 300_000:
        open(f"/tmp/f{made}", "w").close()
        made += 1
except OSError as exc:
    error = exc.errno
report(files=made, errno=error)
raise RuntimeError(f"made {made} files")
"""


@pytest.mark.timeout(240)
def test_300000_files_in_tmp_hit_the_jobs_inode_limit(tmp_path: Path) -> None:
    inodes = 20_000
    repo = policy_repo(tmp_path / "repo", init=FILES)
    job_dir = tmp_path / "work" / "job"
    with HostSampler(tmp_path, job_dir) as host:
        outcome = run_repo(repo.url, job_dir, sandbox_inodes=inodes)
    found = _report(outcome)
    # the checkout and the venv use a few hundred of the job's inodes
    assert inodes - 2000 < found["files"] < inodes, found
    assert found["errno"] == 28, found  # ENOSPC
    assert outcome.status is JobStatus.FAILED
    assert f"inode limit {inodes}" in outcome.message, outcome.message
    _report_json(outcome)
    assert host.mem_drop < 512 * MiB, format_bytes(host.mem_drop)
    _assert_clean_after(job_dir, host)


def test_kernel_memory_of_files_is_charged_to_the_job(tmp_path: Path) -> None:
    """The other half of the reproduction: with inodes to spare, the kernel memory of
    300,000 files (~300 MB) counts against the job's memory limit."""
    config = JobLimitConfig(memory_bytes=64 * MiB, max_processes=16, inodes=1_000_000)
    limits = JobLimits.acquire(config, tmp_path / "job" / "sandbox")
    try:
        code = (
            "import sys\n"
            "for i in range(300_000):\n"
            "    open(f'/tmp/f{i}', 'w').close()\n"
            "    if i % 5000 == 0:\n"
            "        print(i, flush=True)\n"
            "print('all', flush=True)\n"
        )
        sandbox = Sandbox(uid=limits.uid, gid=limits.gid)
        spec = SandboxSpec(
            job_dir=limits.workspace.path,
            read_only=(VENV,),
            tmp_dir=limits.tmp_dir,
            cgroup=limits.cgroup,
        )
        argv, preexec = sandbox.wrap(spec, [sys.executable, "-S", "-c", code])
        done = subprocess.run(
            argv, preexec_fn=preexec, capture_output=True, text=True, timeout=120, check=False
        )
        lines = done.stdout.split()
        assert "all" not in lines, "300,000 files fitted into 64 MiB"
        assert int(lines[-1]) < 300_000
        message = limits.exceeded()
        assert message is not None and "memory limit 64 MiB" in message, message
    finally:
        limits.close()
    assert not mounts_under(tmp_path / "job")


# -- 3. fallocate of 3 x 95 % of the disk limit in the job folder -------------------------

FILL = """
if self.step == 0:
    import errno
    results = []
    for i in range(3):
        try:
            with open(Path(os.environ["HOME"], f"blob{i}"), "wb") as handle:
                os.posix_fallocate(handle.fileno(), 0, CHUNK)
            results.append("ok")
        except OSError as exc:
            results.append(errno.errorcode[exc.errno])
    # the sandbox's /tmp has no budget of its own
    written, tmp_error = 0, None
    try:
        with open("/tmp/fill", "wb", buffering=0) as handle:
            while written < 64 << 20:
                written += handle.write(b"x" * (1 << 20))
    except OSError as exc:
        tmp_error = errno.errorcode[exc.errno]
    report(fallocate=results, tmp_written=written, tmp_error=tmp_error)
return np.zeros(9)
"""


@pytest.mark.timeout(300)
def test_filling_the_disk_fails_the_job_with_report_and_self_test(tmp_path: Path) -> None:
    disk = 200 * MiB
    repo = policy_repo(tmp_path / "repo", get_action=FILL, extra=f"CHUNK = {190 * MiB}")
    job_dir = tmp_path / "work" / "job"
    with HostSampler(tmp_path, job_dir) as host:
        outcome = run_repo(repo.url, job_dir, sandbox_disk_bytes=disk)
    found = _report(outcome)
    assert found["fallocate"] == ["ok", "ENOSPC", "ENOSPC"], found
    assert found["tmp_error"] == "ENOSPC" and found["tmp_written"] <= 10 * MiB, found
    # the host's disk never saw the job's files, nor did its memory beyond the cap (the
    # job's own folder is measured: other processes on the machine move the free disk)
    assert host.peak_job_disk < 100 * MiB, format_bytes(host.peak_job_disk)
    assert host_disk_bytes(job_dir) < 100 * MiB, format_bytes(host_disk_bytes(job_dir))
    assert host.mem_drop < disk + 768 * MiB, format_bytes(host.mem_drop)
    # the job failed naming the limit, and the worker finished it properly
    assert outcome.status is JobStatus.FAILED, outcome.message
    assert "disk limit 200 MiB exceeded by the job's files" in outcome.message
    report = _report_json(outcome)
    assert report["self_test"] is not None and report["self_test"]["passed"], report
    assert report["episodes_completed"] == 1
    _assert_clean_after(job_dir, host)


@pytest.mark.timeout(240)
def test_the_next_job_runs_after_the_limits_were_hit(tmp_path: Path) -> None:
    job_dir = tmp_path / "work" / "job"
    with HostSampler(tmp_path, job_dir) as host:
        outcome = run_repo(policy_repo(tmp_path / "repo").url, job_dir)
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    assert _report_json(outcome)["self_test"]["passed"]
    _assert_clean_after(job_dir, host)


# -- CPU: bandwidth for all the job's processes together -----------------------------------

BUSY = """
started = time.monotonic()
pids = []
for _ in range(2):
    pid = os.fork()
    if pid == 0:
        os.sched_setaffinity(0, range(os.cpu_count()))  # leave the policy's pinned CPU
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            pass
        os._exit(0)
    pids.append(pid)
cpu = 0.0
for pid in pids:
    _, _, usage = os.wait4(pid, 0)
    cpu += usage.ru_utime + usage.ru_stime
report(cpu_s=cpu, wall_s=time.monotonic() - started)
raise RuntimeError("measured")
"""


@pytest.mark.timeout(180)
def test_cpu_bandwidth_bounds_all_processes_together(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", init=BUSY)
    job_dir = tmp_path / "work" / "job"
    with HostSampler(tmp_path, job_dir) as host:
        outcome = run_repo(repo.url, job_dir, sandbox_cpus=0.5)
    found = _report(outcome)
    # two busy processes for 2 s would take up to 4 CPU-seconds; half a CPU gives ~1
    assert 0.5 < found["cpu_s"] < 0.5 * found["wall_s"] * 1.25 + 0.1, found
    assert outcome.status is JobStatus.FAILED  # it raised: throttling itself is no failure
    assert "RuntimeError: measured" in outcome.message, outcome.message
    _assert_clean_after(job_dir, host)


# -- start-up: refuse without limits, sweep what dead workers left -------------------------


def test_startup_check_passes_here(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    assert check_worker_host(WorkerSettings(work_dir=tmp_path / "jobs")) is True
    assert time.perf_counter() - t0 < FINISHES_WITHIN_S
    assert list((tmp_path / "jobs").iterdir()) == []  # the probes left nothing


def test_startup_check_refuses_without_a_mechanism_unless_allowed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def missing(*_: object, **__: object) -> None:
        raise CgroupsUnavailable("cgroup controller(s) memory not available")

    monkeypatch.setattr(cgroups, "probe", missing)
    with pytest.raises(JobLimitsUnavailable, match="memory not available"):
        startup_check(JobLimitConfig(), tmp_path)
    with caplog.at_level(logging.WARNING):
        assert startup_check(JobLimitConfig(), tmp_path, allow_without=True) is False
    assert "WITHOUT PER-JOB LIMITS" in caplog.text
    # a uid range that overlaps an account is refused too (uid 1 is an account's on Debian)
    with pytest.raises(JobLimitsUnavailable, match="belongs to the account"):
        startup_check(JobLimitConfig(uid_first=1, uid_count=1), tmp_path)


def test_job_is_refused_without_limits_unless_allowed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def unavailable(cls: type, *_: object) -> JobLimits:
        raise JobLimitsUnavailable("cannot mount the job's capped tmpfs: EPERM")

    monkeypatch.setattr(JobLimits, "acquire", classmethod(unavailable))
    repo = policy_repo(tmp_path / "repo", init="raise RuntimeError('it ran')")
    refused = run_repo(repo.url, tmp_path / "work" / "job")
    assert refused.status is JobStatus.HOST_ERROR
    assert "refuses to run jobs without per-job limits" in refused.message
    assert "EPERM" in refused.message
    with caplog.at_level(logging.WARNING):
        ran = run_repo(repo.url, tmp_path / "work2" / "job", allow_without_job_limits=True)
    assert ran.status is JobStatus.FAILED and "it ran" in ran.message, ran.message
    assert "WITHOUT PER-JOB LIMITS" in caplog.text


DEAD_WORKER = """
import json, os, signal, subprocess, sys
from pathlib import Path
from trifinger_cluster.worker.job_limits import JobLimitConfig, JobLimits
config = JobLimitConfig(uid_first=int(sys.argv[2]), uid_count=int(sys.argv[3]))
limits = JobLimits.acquire(config, Path(sys.argv[1]))
(limits.workspace.path / "left-behind").write_text("x")
join = limits.cgroup.preexec()
def become_the_job():
    join()  # as root: cgroup.procs is root's
    os.setgroups([])
    os.setresgid(limits.gid, limits.gid, limits.gid)
    os.setresuid(limits.uid, limits.uid, limits.uid)
# a process of the job outside any sandbox: it survives the worker
sleeper = subprocess.Popen(["sleep", "1000"], preexec_fn=become_the_job,
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
print(json.dumps({"uid": limits.uid, "pid": sleeper.pid,
                  "dirs": [str(d) for d in limits.cgroup.dirs.values()]}), flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


#: a range of its own: jobs of other sessions on this host would otherwise lease the dead
#: worker's uid first and clean up before the sweep (which is what they are for)
SWEEP_UIDS = JobLimitConfig(uid_first=79000, uid_count=16)


def test_sweep_removes_what_a_dead_worker_left(tmp_path: Path) -> None:
    workspace = tmp_path / "job" / "sandbox"
    config = SWEEP_UIDS
    dead = subprocess.run(
        [
            sys.executable,
            "-c",
            DEAD_WORKER,
            str(workspace),
            str(config.uid_first),
            str(config.uid_count),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert dead.returncode == -signal.SIGKILL, dead.stderr
    left = json.loads(dead.stdout)
    uid = left["uid"]
    try:
        assert mounts_with_source(f"{job_limits.GROUP_PREFIX}{uid}")
        assert all(Path(d).is_dir() for d in left["dirs"])
        assert left["pid"] in uid_pids(uid)
        t0 = time.perf_counter()
        assert sweep_stale(config) >= 1
        sweep_s = time.perf_counter() - t0
    finally:
        subprocess.run(["umount", "-l", str(workspace)], capture_output=True, check=False)
        subprocess.run(["umount", "-l", str(workspace.parent / "tmp")], check=False)
    assert not mounts_with_source(f"{job_limits.GROUP_PREFIX}{uid}")
    assert not any(Path(d).exists() for d in left["dirs"])
    assert wait_until(lambda: not uid_pids(uid), FINISHES_WITHIN_S), uid_pids(uid)
    assert sweep_s < FINISHES_WITHIN_S, sweep_s
    # and the next job in the same folder starts on a clean workspace
    limits = JobLimits.acquire(config, workspace)
    try:
        assert sorted(p.name for p in workspace.iterdir()) == ["tmp"]
    finally:
        limits.close()


def test_cost_of_creating_and_removing_a_job_cgroup() -> None:
    limits = CgroupLimits(256 * MiB, 32, 1.0)
    t0 = time.perf_counter()
    for i in range(20):
        group = JobCgroup.create(f"trifinger-test-{os.getpid()}-{i}", limits)
        assert all(d.is_dir() for d in group.dirs.values())
        group.remove()
        assert not any(d.exists() for d in group.dirs.values())
    per_group_ms = (time.perf_counter() - t0) / 20 * 1000
    assert per_group_ms < 50, per_group_ms


# -- per-controller discovery (v2 where it has the controller, else v1) ---------------------


def test_controllers_prefer_v2_and_fall_back_to_v1(tmp_path: Path) -> None:
    unified = tmp_path / "unified"
    (unified / "worker").mkdir(parents=True)
    (unified / "worker" / "cgroup.controllers").write_text("cpu pids\n")
    memory = tmp_path / "memory"
    (memory / "w").mkdir(parents=True)  # the mount shows group /box at its top
    mountinfo = (
        f"30 20 0:26 / {unified} rw,relatime - cgroup2 cgroup2 rw\n"
        f"31 20 0:27 /box {memory} rw,relatime - cgroup cgroup rw,memory\n"
        f"32 20 0:28 / {tmp_path / 'pids'} rw,relatime - cgroup cgroup rw,pids\n"
    )
    proc_cgroup = "4:memory:/box/w\n8:pids:/\n0::/worker\n"
    found = cgroups.find_controllers(proc_cgroup, mountinfo)
    assert found["cpu"] == cgroups.Controller("cpu", 2, unified / "worker")
    assert found["pids"] == cgroups.Controller("pids", 2, unified / "worker")
    # the v1 mount's root is /box: the group /box/w is its folder w
    assert found["memory"] == cgroups.Controller("memory", 1, memory / "w")
    with pytest.raises(CgroupsUnavailable, match="memory"):
        cgroups.find_controllers("0::/worker\n", mountinfo)


def test_v2_limits_are_written_to_v2_files(tmp_path: Path) -> None:
    parent = tmp_path / "worker"
    parent.mkdir()
    (parent / "cgroup.subtree_control").write_text("memory pids cpu\n")
    controllers = {n: cgroups.Controller(n, 2, parent) for n in cgroups.CONTROLLERS}
    group = JobCgroup.create("job", CgroupLimits(3 * GiB, 99, 1.5), controllers)
    d = parent / "job"
    assert group.dirs == {n: d for n in cgroups.CONTROLLERS}
    assert (d / "memory.max").read_text() == str(3 * GiB)
    assert (d / "pids.max").read_text() == "99"
    assert (d / "cpu.max").read_text() == "150000 100000"
    (d / "memory.events").write_text("low 0\nhigh 0\nmax 7\noom 1\noom_kill 1\n")
    (d / "pids.events").write_text("max 0\n")
    assert group.events() == cgroups.CgroupEvents(oom_kills=1, pids_max=0)


# -- the uid pool and the keyrings ------------------------------------------------------------

_libc = ctypes.CDLL(None, use_errno=True)
_ADD_KEY, _REQUEST_KEY, _KEYCTL = 248, 249, 250  # x86_64


def _as_uid(uid: int, action: Any) -> int:
    """Run ``action()`` (returns an exit code) in a child switched to ``uid``."""

    def child() -> None:
        os._exit(action())

    done = subprocess.run(
        ["/bin/true"], user=uid, group=uid, extra_groups=[], preexec_fn=child, check=False
    )
    return done.returncode


def _plant_key(uid: int) -> int:
    def plant() -> int:
        data = b"secret"
        user = _libc.syscall(_ADD_KEY, b"user", b"k", data, len(data), -4)  # @u
        persistent = _libc.syscall(_KEYCTL, 22, -1, -2)  # KEYCTL_GET_PERSISTENT -> @p
        kept = _libc.syscall(_ADD_KEY, b"user", b"kp", data, len(data), persistent)
        return 0 if user > 0 and kept > 0 else 1

    return _as_uid(uid, plant)


def _sees_key(uid: int) -> bool:
    def look() -> int:
        user = _libc.syscall(_REQUEST_KEY, b"user", b"k", None, 0)
        persistent = _libc.syscall(_KEYCTL, 22, -1, -2)
        kept = _libc.syscall(_KEYCTL, 10, persistent, b"user", b"kp", 0)  # KEYCTL_SEARCH
        return 0 if user > 0 or kept > 0 else 3

    return _as_uid(uid, look) == 0


@pytest.mark.skipif(os.uname().machine != "x86_64", reason="x86_64 syscall numbers")
def test_keys_survive_processes_until_the_lease_clears_them() -> None:
    with UidPool().acquire() as lease:
        assert _plant_key(lease.uid) == 0
        # the kernel keeps a uid's keyrings after its processes are gone ...
        assert _sees_key(lease.uid)
        clear_keyrings(lease.uid)
        # ... until they are cleared, as every lease and release does
        assert not _sees_key(lease.uid)
        assert _plant_key(lease.uid) == 0
    free = UidPool(lease.uid, 1).free_uids()
    try:
        assert free, "the uid is still leased after release"
        assert not _sees_key(lease.uid)
    finally:
        for _, fd in free:
            os.close(fd)


HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o600)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
time.sleep(60)
"""


def test_uid_leases_are_exclusive_across_processes(tmp_path: Path) -> None:
    pool = UidPool(first=71000 + os.getpid() % 1000 * 3, count=3, lock_dir=tmp_path)
    other = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(tmp_path / f"uid-{pool.first}.lock")],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert other.stdout is not None and other.stdout.readline().strip() == "held"
        with pool.acquire() as a, pool.acquire() as b:
            # the first uid is another process's; the two leases of this one differ
            assert {a.uid, b.uid} == {pool.first + 1, pool.first + 2}
            with pytest.raises(RuntimeError, match="all 3 sandbox uids"):
                pool.acquire()
    finally:
        other.kill()
        other.wait()
    # the kernel dropped the dead holder's lock: the first uid is free again
    with pool.acquire() as again:
        assert again.uid == pool.first
