"""The bubblewrap sandbox, measured with real bwrap: each test runs a small Python program
inside and asserts one property from the outside (or from what the program prints).

As root, the module's sandboxes run as a uid it leases from the sandbox uid pool, so that
process counts are its own even while other sandboxes run on this host."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import resource
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from suite_report import missing_on_host

from trifinger_cluster.worker.cgroups import CgroupLimits, JobCgroup
from trifinger_cluster.worker.sandbox import (
    Sandbox,
    SandboxLimits,
    SandboxSpec,
    SandboxUnavailable,
    probe,
)
from trifinger_cluster.worker.sandbox_identity import UidLease, UidPool

#: this module's own uid (held until the module's last test), so that no other sandbox
#: on the host shares its process count
_LEASE: UidLease | None = UidPool().acquire() if os.geteuid() == 0 else None
SANDBOX = Sandbox(uid=_LEASE.uid, gid=_LEASE.gid) if _LEASE is not None else Sandbox()


@pytest.fixture(scope="module", autouse=True)
def _release_the_uid() -> Iterator[None]:
    yield
    if _LEASE is not None:
        _LEASE.release()


#: the test interpreter is the project venv; bind it (and the interpreter it points at,
#: sys.base_prefix, which Sandbox binds by default)
VENV = Path(sys.prefix)
#: how long a busy loop under a 1 s CPU-time limit may take here to be killed (1 CPU-s
#: is several seconds of wall time on a loaded machine): a wide margin, below
#: run_in_sandbox's 30 s timeout; the property is that the limit acts, not how fast
KILLED_WITHIN_S = 20.0


def _spec(job: Path, limits: SandboxLimits | None = None, **kw: object) -> SandboxSpec:
    job.mkdir(parents=True, exist_ok=True)
    return SandboxSpec(
        job_dir=job,
        read_only=(VENV, *kw.pop("read_only", ())),  # type: ignore[misc]
        limits=limits or SandboxLimits(),
        **kw,
    )


def run_in_sandbox(
    tmp_path: Path,
    code: str,
    *args: str,
    limits: SandboxLimits | None = None,
    timeout: float = 30,
    sandbox: Sandbox = SANDBOX,
    **kw: object,
) -> subprocess.CompletedProcess[str]:
    argv, preexec = sandbox.wrap(
        _spec(tmp_path / "job", limits, **kw), [sys.executable, "-c", code, *args]
    )
    return subprocess.run(
        argv, preexec_fn=preexec, capture_output=True, text=True, timeout=timeout, check=False
    )


def out_json(proc: subprocess.CompletedProcess[str]) -> Any:
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def uid_pids(uid: int) -> list[int]:
    """Host pids whose real uid is ``uid`` (zombies included)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as f:
                for line in f:
                    if line.startswith("Uid:"):
                        if int(line.split()[1]) == uid:
                            pids.append(int(entry))
                        break
        except OSError:
            continue
    return pids


def live_pids_with(marker: str) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                if marker.encode() in f.read():
                    found.append(int(entry))
        except OSError:
            continue
    return found


def wait_until(pred: object, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


# -- availability ------------------------------------------------------------------------


def test_probe_succeeds_here() -> None:
    probe()
    SANDBOX.probe()


def test_probe_without_bwrap_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(SandboxUnavailable, match="apt-get install bubblewrap"):
        Sandbox(bwrap=tmp_path / "no-such-bwrap").probe()
    with pytest.raises(SandboxUnavailable, match="apt-get install bubblewrap"):
        probe(tmp_path / "no-such-bwrap")


def test_probe_when_namespaces_fail_reports_stderr(tmp_path: Path) -> None:
    fake = tmp_path / "bwrap"
    fake.write_text("#!/bin/sh\necho 'bwrap: No permissions to create new namespace' >&2\nexit 1\n")
    fake.chmod(0o755)
    with pytest.raises(SandboxUnavailable, match=r"cannot create namespaces.*No permissions"):
        Sandbox(bwrap=fake).probe()


def test_refuses_unless_unsandboxed_is_explicit(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(SandboxUnavailable):
        Sandbox.create(bwrap=tmp_path / "missing")
    with caplog.at_level(logging.WARNING):
        dev = Sandbox.create(bwrap=tmp_path / "missing", allow_unsandboxed=True)
    assert dev.unsandboxed
    assert "WITHOUT isolation" in caplog.text
    monkeypatch.setenv("WORKER_TOKEN", "s3cret")
    code = (
        "import os, json\n"
        "try:\n    bytearray(50 * 1024**3); mem = 'allocated'\n"
        "except MemoryError:\n    mem = 'MemoryError'\n"
        "print(json.dumps([os.environ.get('WORKER_TOKEN'), mem]))"
    )
    argv, _ = dev.wrap(_spec(tmp_path / "job"), [sys.executable, "-c", code])
    assert "bwrap" not in argv[0]
    # still: cleared environment and rlimits
    assert out_json(run_in_sandbox(tmp_path, code, sandbox=dev)) == [None, "MemoryError"]


# -- network -----------------------------------------------------------------------------

NET_CODE = """
import json, socket, sys
res = {}
def attempt(name, host, port):
    try:
        socket.create_connection((host, port), timeout=3).close()
        res[name] = "connected"
    except OSError as exc:
        res[name] = type(exc).__name__
attempt("host_loopback", "127.0.0.1", int(sys.argv[1]))
attempt("outside", "1.1.1.1", 443)
try:
    socket.getaddrinfo("example.com", 443)
    res["dns"] = "resolved"
except OSError as exc:
    res["dns"] = type(exc).__name__
print(json.dumps(res))
"""


def test_no_network(tmp_path: Path) -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = str(server.getsockname()[1])
        socket.create_connection(("127.0.0.1", int(port)), timeout=3).close()  # reachable here
        res = out_json(run_in_sandbox(tmp_path, NET_CODE, port))
        assert res == {
            "host_loopback": "ConnectionRefusedError",  # the sandbox has its own loopback
            "outside": "OSError",  # network unreachable
            "dns": "gaierror",
        }, res
        # control: the same program with network=True reaches the host's server
        shared = out_json(run_in_sandbox(tmp_path, NET_CODE, port, network=True))
        assert shared["host_loopback"] == "connected"


# -- file system -------------------------------------------------------------------------


def test_unbound_host_files_are_invisible(tmp_path: Path) -> None:
    (tmp_path / "worker").mkdir()
    (tmp_path / "worker" / "token").write_text("s3cret")
    (tmp_path / "other-job").mkdir()
    (tmp_path / "other-job" / "result.json").write_text("{}")
    code = (
        "import json, os, sys\n"
        "paths = sys.argv[1:]\n"
        "print(json.dumps({p: os.path.exists(p) for p in paths} | "
        "{'siblings': sorted(os.listdir(os.path.dirname(os.getcwd())))}))"
    )
    probes = [
        str(tmp_path / "worker" / "token"),
        str(tmp_path / "other-job" / "result.json"),
        # the project's own files: the checkout is not the sandbox's business
        str(Path(__file__).resolve().parents[1] / "README.md"),
        "/home",
        "/var",
        "/run",
        "/sys",
        "/etc/passwd",
        "/etc/shadow",
    ]
    res = out_json(run_in_sandbox(tmp_path, code, *probes))
    assert res == {p: False for p in probes} | {"siblings": ["job"]}


def test_root_shows_only_the_python_prefix(tmp_path: Path) -> None:
    """Of a top folder that holds the interpreter or the venv (``/root`` for a pyenv
    Python, the checkout's folder for the venv), the sandbox shows only the entry on the
    way to them; ``/root`` and ``/home`` are not there at all when they hold neither."""
    bound = [Path(sys.base_prefix), VENV, tmp_path / "job"]
    holders = {
        Path("/", path.parts[1])
        for path in bound[:2]
        if len(path.parts) > 2 and not path.is_relative_to("/usr")
    }
    probes = sorted(map(str, holders | {Path("/root"), Path("/home")}))
    code = (
        "import json, os, sys\n"
        "print(json.dumps({t: sorted(os.listdir(t)) if os.path.isdir(t) else None"
        " for t in sys.argv[1:]}))"
    )
    inside = out_json(run_in_sandbox(tmp_path, code, *probes))
    for top in map(Path, probes):
        if top in holders:
            on_the_way = sorted({p.parts[2] for p in bound if p.is_relative_to(top)})
            assert inside[str(top)] == on_the_way, top
        else:
            assert inside[str(top)] is None, top


def test_host_tmp_is_not_writable_or_visible(tmp_path: Path) -> None:
    name = f"sandbox-test-{uuid.uuid4().hex}"
    host_marker = Path("/tmp") / f"{name}-host"
    host_marker.write_text("host")
    try:
        code = (
            "import json, os, sys\n"
            "open('/tmp/' + sys.argv[1], 'w').write('x')\n"
            "print(json.dumps([os.path.exists('/tmp/' + sys.argv[1] + '-host'),"
            " os.path.exists('/tmp/' + sys.argv[1])]))"
        )
        assert out_json(run_in_sandbox(tmp_path, code, name)) == [False, True]
        assert not (Path("/tmp") / name).exists()  # it went to the sandbox's private tmpfs
    finally:
        host_marker.unlink()


def test_job_dir_writable_everything_else_read_only(tmp_path: Path) -> None:
    code = (
        "import json, os, sys\n"
        "res = {}\n"
        "for p in ['out.txt', sys.prefix + '/x', '/usr/x', '/etc/x', '/x']:\n"
        "    try:\n        open(p, 'w').write('data'); res[p] = 'ok'\n"
        "    except OSError as exc:\n        res[p] = exc.__class__.__name__\n"
        "print(json.dumps([os.getcwd(), res]))"
    )
    cwd, res = out_json(run_in_sandbox(tmp_path, code))
    assert cwd == str(tmp_path / "job")
    assert res.pop("out.txt") == "ok"
    assert set(res.values()) <= {"OSError", "PermissionError", "FileNotFoundError"}, res
    assert (tmp_path / "job" / "out.txt").read_text() == "data"
    assert not (VENV / "x").exists()


def test_job_venv_and_policy_interface_importable(tmp_path: Path) -> None:
    import trifinger_cluster.policy_interface as pi

    src = Path(pi.__file__).parent
    code = (
        "import json, trifinger_cluster.policy_interface as pi, numpy\n"
        "print(json.dumps(pi.__file__))"
    )
    assert out_json(run_in_sandbox(tmp_path, code, read_only=[src])) == pi.__file__


# -- process -----------------------------------------------------------------------------


def test_environment_is_cleared(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WORKER_TOKEN", "s3cret")
    code = "import json, os; print(json.dumps(dict(os.environ)))"
    env = out_json(run_in_sandbox(tmp_path, code, env={"JOB_ID": "42"}))
    assert isinstance(env, dict)
    assert "WORKER_TOKEN" not in env
    assert env["JOB_ID"] == "42"
    assert env["HOME"] == str(tmp_path / "job")
    assert env["LANG"] == "C.UTF-8" and env["PYTHONDONTWRITEBYTECODE"] == "1"
    assert set(env) <= {
        "PATH", "HOME", "TMPDIR", "LANG", "LC_ALL", "PYTHONDONTWRITEBYTECODE", "USER",
        "LOGNAME", "PWD", "JOB_ID",
    }  # fmt: skip


def test_own_pid_namespace(tmp_path: Path) -> None:
    code = (
        "import json, os, signal, sys\n"
        "res = {'pid': os.getpid(), 'ppid': os.getppid(), 'n': len([p for p in "
        "os.listdir('/proc') if p.isdigit()])}\n"
        "for name, pid in [('host_test', int(sys.argv[1])), ('parent', os.getppid())]:\n"
        "    try:\n        os.kill(pid, signal.SIGKILL); res[name] = 'killed'\n"
        "    except OSError as exc:\n        res[name] = exc.__class__.__name__\n"
        "print(json.dumps(res))"
    )
    res = out_json(run_in_sandbox(tmp_path, code, str(os.getpid())))
    assert isinstance(res, dict)
    assert res["pid"] < 10 and res["ppid"] == 1 and res["n"] <= 3, res
    assert res["host_test"] == "ProcessLookupError"  # the host's pids do not exist inside
    assert res["parent"] == "PermissionError"  # bwrap's init runs as another user
    os.kill(os.getpid(), 0)  # and we are alive


def test_capabilities_dropped_and_unprivileged(tmp_path: Path) -> None:
    code = (
        "import json, os\n"
        "st = dict(l.split(':', 1) for l in open('/proc/self/status'))\n"
        "print(json.dumps({k: st[k].strip() for k in "
        "['CapInh', 'CapPrm', 'CapEff', 'CapBnd', 'CapAmb', 'NoNewPrivs']} | "
        "{'uid': os.getuid(), 'euid': os.geteuid(), 'groups': os.getgroups()}))"
    )
    res = out_json(run_in_sandbox(tmp_path, code))
    assert isinstance(res, dict)
    for cap in ("CapInh", "CapPrm", "CapEff", "CapBnd", "CapAmb"):
        assert int(res[cap], 16) == 0, res
    assert res["NoNewPrivs"] == "1"
    assert res["uid"] == res["euid"] == SANDBOX.uid
    assert res["groups"] in ([], [SANDBOX.gid])


#: what the sandboxed code tries: the issue's ``unshare(CLONE_NEWUSER | CLONE_NEWNS)``,
#: then a thread and a child process (clone3 falls back to clone), and ``unshare -U``
USER_NAMESPACE_PROBE = """
import ctypes, json, os, subprocess, threading
libc = ctypes.CDLL(None, use_errno=True)
result = libc.unshare(0x10000000 | 0x00020000)
errno = ctypes.get_errno()
threads = []
thread = threading.Thread(target=lambda: threads.append(1))
thread.start()
thread.join()
child = subprocess.run(["unshare", "-U", "-r", "true"], capture_output=True, text=True)
print(json.dumps({"result": result, "errno": errno, "thread": threads == [1],
                  "unshare_cmd": child.returncode, "stderr": child.stderr.strip()}))
"""


def test_the_sandboxed_code_cannot_make_a_user_namespace(tmp_path: Path) -> None:
    res = out_json(run_in_sandbox(tmp_path, USER_NAMESPACE_PROBE))
    assert (res["result"], res["errno"]) == (-1, errno.EPERM), res
    assert res["thread"], res  # threads (clone3 refused, clone allowed) still start
    assert res["unshare_cmd"] != 0 and "Operation not permitted" in res["stderr"], res


def test_address_space_limit(tmp_path: Path) -> None:
    before = resource.getrlimit(resource.RLIMIT_AS)
    code = (
        "import json\n"
        "small = bytearray(100 * 1024**2)\n"
        "try:\n    bytearray(50 * 1024**3); res = 'allocated'\n"
        "except MemoryError:\n    res = 'MemoryError'\n"
        "print(json.dumps(res))"
    )
    assert out_json(run_in_sandbox(tmp_path, code)) == "MemoryError"
    assert resource.getrlimit(resource.RLIMIT_AS) == before  # only the child was limited


def test_file_size_limit(tmp_path: Path) -> None:
    limits = SandboxLimits(file_size_bytes=1024**2)
    code = (
        "import errno, json\n"
        "try:\n"
        "    with open('big', 'wb') as f:\n        f.write(b'x' * (2 * 1024**2))\n"
        "    res = 'written'\n"
        "except OSError as exc:\n    res = errno.errorcode[exc.errno]\n"
        "print(json.dumps(res))"
    )
    assert out_json(run_in_sandbox(tmp_path, code, limits=limits)) == "EFBIG"
    assert (tmp_path / "job" / "big").stat().st_size <= 1024**2


def test_cpu_time_limit(tmp_path: Path) -> None:
    t0 = time.monotonic()
    proc = run_in_sandbox(tmp_path, "while True: pass", limits=SandboxLimits(cpu_time_s=1))
    assert proc.returncode != 0
    assert time.monotonic() - t0 < KILLED_WITHIN_S


FORK_BOMB = """
import os, time
deadline = time.monotonic() + 4  # guard: the bomb stops forking by itself
while time.monotonic() < deadline:
    try:
        os.fork()
    except OSError:
        time.sleep(0.01)
time.sleep(60)  # hold every process until the test kills the sandbox
"""


def test_fork_bomb_is_contained(tmp_path: Path) -> None:
    uid = SANDBOX.uid
    # processes of earlier sandboxes may still be exiting
    assert wait_until(lambda: not uid_pids(uid), 5), "another process runs as the sandbox uid"
    host_before = len([p for p in os.listdir("/proc") if p.isdigit()])
    limits = SandboxLimits(max_processes=64)
    argv, preexec = SANDBOX.wrap(_spec(tmp_path / "job", limits), [sys.executable, "-c", FORK_BOMB])
    proc = subprocess.Popen(
        argv, preexec_fn=preexec, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    peak_uid, peak_host = 0, 0
    try:
        deadline = time.monotonic() + 6
        while time.monotonic() < deadline and proc.poll() is None:
            peak_uid = max(peak_uid, len(uid_pids(uid)))
            peak_host = max(peak_host, len([p for p in os.listdir("/proc") if p.isdigit()]))
            time.sleep(0.05)
    finally:
        # a 20 s wall limit at most: killing bwrap kills the PID namespace's init, and the
        # kernel then kills every process inside
        proc.kill()
        proc.wait(timeout=20)
    assert 32 <= peak_uid <= 64, peak_uid  # the bomb ran, and hit the limit
    assert peak_host - host_before < 100, (host_before, peak_host)
    assert wait_until(lambda: not uid_pids(uid), 10), "sandboxed processes survived"


def test_dies_with_parent(tmp_path: Path) -> None:
    marker = f"sleeper-{uuid.uuid4().hex}"
    argv, _ = SANDBOX.wrap(
        _spec(tmp_path / "job"),
        [sys.executable, "-c", "import time; time.sleep(1000)", marker],
    )
    intermediate = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import json, subprocess, sys; subprocess.Popen(json.loads(sys.argv[1])).wait()",
            json.dumps(argv),
        ]
    )
    try:

        def sleeper_running() -> bool:
            return any(_is_python(p) for p in live_pids_with(marker))

        assert wait_until(sleeper_running, 10), "sandboxed sleeper did not start"
        intermediate.send_signal(signal.SIGKILL)
        intermediate.wait(timeout=10)
        assert wait_until(lambda: not live_pids_with(marker), 10), live_pids_with(marker)
    finally:
        intermediate.kill()
        for pid in live_pids_with(marker):
            _kill_quietly(pid)


def _is_python(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            first: Sequence[bytes] = f.read().split(b"\0")
        return b"python" in first[0]
    except OSError:
        return False


def _kill_quietly(pid: int) -> None:
    with contextlib.suppress(OSError):
        os.kill(pid, signal.SIGKILL)


# -- the job's writable places and its cgroup ----------------------------------------------


def test_tmp_dir_is_bound_at_tmp(tmp_path: Path) -> None:
    tmp_dir = tmp_path / "job-tmp"
    tmp_dir.mkdir()
    code = (
        "import json, os\n"
        "open('/tmp/made-inside', 'w').write('x')\n"
        "print(json.dumps(sorted(os.listdir('/tmp'))))"
    )
    # (with the job folder under /tmp, bwrap adds its parents there too)
    assert "made-inside" in out_json(run_in_sandbox(tmp_path, code, tmp_dir=tmp_dir))
    assert (tmp_dir / "made-inside").read_text() == "x"
    assert tmp_dir.stat().st_uid == SANDBOX.uid or not SANDBOX.drops_uid


def test_symlinked_tmp_dir_is_refused(tmp_path: Path) -> None:
    # bwrap binds as root: a symlink the job planted would expose the host's folder
    (tmp_path / "tmp-link").symlink_to("/etc")
    with pytest.raises(FileNotFoundError, match="not a directory"):
        SANDBOX.wrap(_spec(tmp_path / "job", tmp_dir=tmp_path / "tmp-link"), ["/bin/true"])


@pytest.mark.skipif(os.geteuid() != 0, reason=missing_on_host("root (the chown needs it)"))
def test_chown_leaves_what_lies_in_tmp_dir_alone(tmp_path: Path) -> None:
    job = tmp_path / "job"
    (job / "tmp" / "made-by-bwrap").mkdir(parents=True)
    (job / "repo").mkdir()
    SANDBOX.prepare_job_dir(job, opaque=job / "tmp")
    assert (job / "repo").stat().st_uid == SANDBOX.uid
    assert (job / "tmp").stat().st_uid == SANDBOX.uid
    # e.g. the parents of a job folder that lies under /tmp: they stay root's
    assert (job / "tmp" / "made-by-bwrap").stat().st_uid == 0


@pytest.fixture
def job_cgroup() -> Iterator[JobCgroup]:
    if os.geteuid() != 0:
        pytest.skip(missing_on_host("root (job cgroups need it)"))
    group = JobCgroup.create(
        f"trifinger-test-sandbox-{os.getpid()}", CgroupLimits(256 * 1024**2, 32, 1.0)
    )
    try:
        yield group
    finally:
        group.remove()


def test_sandboxed_processes_are_in_the_job_cgroup(tmp_path: Path, job_cgroup: JobCgroup) -> None:
    argv, preexec = SANDBOX.wrap(
        _spec(tmp_path / "job", cgroup=job_cgroup),
        [sys.executable, "-c", "import time; time.sleep(30)"],
    )
    proc = subprocess.Popen(argv, preexec_fn=preexec)
    try:
        # bwrap itself and the sandboxed program: all joined before exec
        assert wait_until(lambda: len(job_cgroup.pids()) >= 3, 10), job_cgroup.pids()
        assert proc.pid in job_cgroup.pids()
    finally:
        job_cgroup.kill_all()
        proc.wait(timeout=10)
    assert job_cgroup.pids() == []


def test_cgroup_memory_limit_covers_all_children(tmp_path: Path, job_cgroup: JobCgroup) -> None:
    # each child stays far below RLIMIT_AS; together they exceed the group's 256 MiB
    code = (
        "import json, os, time\n"
        "pids = []\n"
        "for _ in range(3):\n"
        "    pid = os.fork()\n"
        "    if pid == 0:\n"
        "        b = bytearray(120 * 1024**2)\n"
        "        b[::4096] = b'1' * len(range(0, len(b), 4096))\n"
        "        time.sleep(2)\n"
        "        os._exit(0)\n"
        "    pids.append(pid)\n"
        "print(json.dumps([os.waitstatus_to_exitcode(os.waitpid(p, 0)[1]) for p in pids]))"
    )
    codes = out_json(run_in_sandbox(tmp_path, code, cgroup=job_cgroup))
    assert -signal.SIGKILL in codes, codes
    assert job_cgroup.events().oom_kills >= 1
