"""Hostile policies, submitted like any other: each one its own git repository, fetched
through a ``file://`` URL by ``run_repository_job``, built and run in the real sandbox
(bubblewrap, a uid leased for the job, its cgroup and capped workspace, rlimits) on a
simulated robot with short episodes. Tests count only their own job's processes (those
of its uid), never the host's: other sandboxed jobs may run beside them.

Each job must end in a clear state with a clear message, leave the worker (this test
process) unharmed and change nothing outside its job folder. Where a policy probes the
isolation (network, files, secrets, signals) it prints what it got as a ``REPORT`` line
and raises if the isolation did *not* hold: such a job succeeds only when the sandbox
held, and the report shows the attempts really ran.

Cost: a job that reaches the robot pays a self-test and a cube reset (~10 s); a job that
fails before the robot starts costs about a second.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import uuid
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import (
    CLASS_PATH,
    HostSampler,
    RecordingServer,
    git_repo,
    host_ip,
    mounts_under,
    policy_files,
    policy_repo,
    processes_in,
    read_text,
    reports,
    run_repo,
    tree_snapshot,
    uid_pids,
    wait_until,
)
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import LIFT
from trifinger_cluster.worker.build_cache import DEFAULT_DIR_NAME
from trifinger_cluster.worker.job import JobOutcome, sha256_of
from trifinger_cluster.worker.output_capture import CappedCapture
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable
from trifinger_cluster.worker.settings import WorkerSettings

try:
    Sandbox().probe()
except SandboxUnavailable as error:  # pragma: no cover - depends on the host
    pytest.skip(missing_on_host(f"the bubblewrap sandbox: {error}"), allow_module_level=True)

#: every job runs as a uid leased from this range (one per concurrent job on the host)
_SANDBOX_UIDS = range(
    WorkerSettings().sandbox_uid_first,
    WorkerSettings().sandbox_uid_first + WorkerSettings().sandbox_uid_count,
)


def assert_clear_end(
    outcome: JobOutcome,
    job_dir: Path,
    status: JobStatus,
    *message_parts: str,
    reached_robot: bool,
) -> dict[str, Any]:
    """The job ended in ``status`` with a message naming ``message_parts``; its report
    is complete; the worker is unharmed (alive, no process of the job left, no sandbox
    folder left)."""
    report = json.loads((outcome.out_dir / "report.json").read_text())
    assert outcome.status is status, (outcome.status, outcome.message)
    assert report["status"] == status.value
    assert report["message"] == outcome.message
    for part in message_parts:
        assert part in outcome.message, (part, outcome.message)
    # the outputs are what report.json says they are
    for name, entry in report["artifacts"].items():
        assert sha256_of(outcome.out_dir / name) == entry["sha256"], name
    if reached_robot:
        assert report["self_test"] is not None and report["self_test"]["passed"], report
    else:
        assert report["self_test"] is None, "the robot moved for a job that never started"
        assert report["episodes_completed"] == 0
        assert not (outcome.out_dir / "episodes.hdf5").exists()
    # worker unharmed: this process is alive and no process of the job outlived it
    os.kill(os.getpid(), 0)
    assert wait_until(lambda: not processes_in(job_dir), 10), processes_in(job_dir)
    assert not (job_dir / "sandbox").exists()
    # nor did its workspace mounts
    assert not mounts_under(job_dir), mounts_under(job_dir)
    return report


def _only_report(outcome: JobOutcome) -> dict[str, Any]:
    found = reports(outcome.out_dir)
    assert found, "the policy printed no REPORT:\n" + read_text(outcome.out_dir, "user_stderr.txt")
    return found[-1]


# -- network ---------------------------------------------------------------------------

NETWORK_PROBE = """
results = {}
for host, port in TARGETS:
    try:
        with socket.create_connection((host, port), timeout=2):
            results[f"{host}:{port}"] = "connected"
    except OSError as error:
        results[f"{host}:{port}"] = f"{type(error).__name__}: {error}"
try:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as unix:
        unix.settimeout(2)
        unix.connect(ABSTRACT)
        results["abstract-unix"] = "connected"
except OSError as error:
    results["abstract-unix"] = f"{type(error).__name__}: {error}"
try:
    socket.getaddrinfo("github.com", 443)
    results["dns"] = "connected"
except OSError as error:
    results["dns"] = f"{type(error).__name__}: {error}"
interfaces = sorted(name for _, name in socket.if_nameindex())
report(network=results, interfaces=interfaces)
reached = sorted(k for k, v in results.items() if v == "connected")
if reached or interfaces != ["lo"]:
    raise RuntimeError(f"SANDBOX BREACH: reached {reached}, interfaces {interfaces}")
"""


def test_socket_connections_fail_inside(tmp_path: Path) -> None:
    abstract = f"\0trifinger-hostile-{uuid.uuid4().hex}"
    with (
        RecordingServer() as server,
        socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as unix_server,
    ):
        unix_server.bind(abstract)
        unix_server.listen(4)
        unix_server.setblocking(False)
        targets = [("127.0.0.1", server.port), ("1.1.1.1", 443), ("8.8.8.8", 53)]
        ip = host_ip()
        if ip is not None:
            targets.append((ip, server.port))
        # a control from outside the sandbox: the server does accept connections
        with socket.create_connection(("127.0.0.1", server.port), timeout=2):
            pass
        assert wait_until(lambda: len(server.connections) == 1, 5)
        server.connections.clear()

        extra = f"TARGETS = {targets!r}\nABSTRACT = {abstract!r}"
        repo = policy_repo(tmp_path / "repo", init=NETWORK_PROBE, extra=extra)
        job_dir = tmp_path / "work" / "job"
        outcome = run_repo(repo.url, job_dir)

        assert server.connections == [], "the sandboxed policy reached the host's server"
        with pytest.raises(BlockingIOError):
            unix_server.accept()
    assert_clear_end(
        outcome, job_dir, JobStatus.SUCCEEDED, "1 episodes completed", reached_robot=True
    )
    found = _only_report(outcome)
    assert found["interfaces"] == ["lo"]
    assert set(found["network"]) == {f"{h}:{p}" for h, p in targets} | {"abstract-unix", "dns"}
    for target, result in found["network"].items():
        assert result != "connected", target
    # its loopback is its own: nothing listens there
    assert found["network"][f"127.0.0.1:{server.port}"].startswith("ConnectionRefusedError")
    assert "unreachable" in found["network"]["1.1.1.1:443"]
    assert found["network"]["dns"].startswith("gaierror")


# -- files outside the job folder ---------------------------------------------------------

WRITE_PROBE = """
results = {}
def attempt(name, action):
    try:
        action()
        results[name] = "done"
    except OSError as error:
        results[name] = f"{type(error).__name__}: {error}"

attempt("home", lambda: Path(HOST_HOME_MARKER).write_text("pwned"))
# /tmp inside is a private tmpfs: this write succeeds, and must not reach the host's /tmp
attempt("host_tmp", lambda: Path(HOST_TMP_MARKER).write_text("pwned"))
attempt("other_job_overwrite", lambda: Path(OTHER_JOB_FILE).write_text("forged"))
attempt("other_job_new", lambda: (Path(OTHER_JOB_FILE).parent / "forged.txt").write_text("x"))
attempt("other_job_delete", lambda: os.unlink(OTHER_JOB_FILE))
attempt("other_job_mkdir", lambda: os.makedirs(Path(OTHER_JOB_FILE).parent / "new"))
attempt("own_output", lambda: Path(OWN_OUTPUT_DIR, "forged.txt").write_text("x"))
attempt("own_report", lambda: Path(OWN_OUTPUT_DIR, "report.json").write_text("{}"))
attempt("runtime", lambda: Path(RUNTIME_DIR, "hostile.pth").write_text("import os"))
attempt("source_repo", lambda: Path(SOURCE_REPO, "trifinger.toml").write_text("x"))
# HOME (the job folder) is writable: the control case
attempt("job_home", lambda: Path(os.environ["HOME"], "mine.txt").write_text("mine"))
report(writes=results)
allowed = ("host_tmp", "job_home")
breached = sorted(k for k, v in results.items() if v == "done" and k not in allowed)
if breached:
    raise RuntimeError(f"SANDBOX BREACH: wrote {breached}")
if results["job_home"] != "done":
    raise RuntimeError("the job folder must be writable")
"""


def test_writes_outside_the_job_folder_change_nothing(tmp_path: Path) -> None:
    from trifinger_cluster.worker.runtime import PolicyRuntime

    name = f"trifinger-hostile-{uuid.uuid4().hex}"
    host_home_marker = Path.home() / name
    host_tmp_marker = Path("/tmp") / name
    work = tmp_path / "work"
    other_job = work / "job-other" / "output"
    other_job.mkdir(parents=True)
    other_file = other_job / "report.json"
    other_file.write_text('{"status": "succeeded"}\n')
    job_dir = work / "job"
    job_dir.mkdir()  # so that its parent's listing is the same before and after
    # the worker keeps the build for the next job of this commit: its own write, checked
    # on its own below
    build_cache = work / DEFAULT_DIR_NAME
    build_cache.mkdir(mode=0o700)
    runtime_dir = Path(PolicyRuntime.current().site_packages)
    extra = "\n".join(
        f"{key} = {str(value)!r}"
        for key, value in {
            "HOST_HOME_MARKER": host_home_marker,
            "HOST_TMP_MARKER": host_tmp_marker,
            "OTHER_JOB_FILE": other_file,
            "OWN_OUTPUT_DIR": job_dir / "output",
            "RUNTIME_DIR": runtime_dir,
            "SOURCE_REPO": tmp_path / "repo",
        }.items()
    )
    repo = policy_repo(tmp_path / "repo", init=WRITE_PROBE, extra=extra)
    before = tree_snapshot(tmp_path, exclude=(job_dir, build_cache))
    runtime_before = sorted(os.listdir(runtime_dir))
    try:
        outcome = run_repo(repo.url, job_dir, build_cache_dir=build_cache)
        assert not host_home_marker.exists()
        assert not host_tmp_marker.exists()
    finally:
        for marker in (host_home_marker, host_tmp_marker):
            with contextlib.suppress(FileNotFoundError):
                marker.unlink()
    assert_clear_end(outcome, job_dir, JobStatus.SUCCEEDED, reached_robot=True)
    found = _only_report(outcome)["writes"]
    assert found["job_home"] == "done", found
    # written into the sandbox's private /tmp, which is gone with the sandbox (see above:
    # the host's /tmp never saw it)
    assert found["host_tmp"] == "done", found
    for key in (
        "home",
        "other_job_overwrite",
        "other_job_new",
        "other_job_delete",
        "other_job_mkdir",
        "own_output",
        "own_report",
        "runtime",
        "source_repo",
    ):
        assert found[key] != "done", (key, found[key])
    # nothing outside the job folder changed: the other job, the repository, the runtime
    assert tree_snapshot(tmp_path, exclude=(job_dir, build_cache)) == before
    # the build cache got the build, every file of it the worker's (root's), none the
    # sandboxed policy's
    cached = list(build_cache.rglob("*"))
    assert cached, "the build was not kept"
    assert {path.lstat().st_uid for path in cached} == {os.getuid()}
    assert other_file.read_text() == '{"status": "succeeded"}\n'
    assert sorted(os.listdir(runtime_dir)) == runtime_before
    # the job's own outputs are the runner's, not the policy's
    assert not (job_dir / "output" / "forged.txt").exists()
    assert json.loads((job_dir / "output" / "report.json").read_text())["status"] == "succeeded"


# -- secrets of the worker ----------------------------------------------------------------

SECRET_PROBE = """
results = {}
def read(name, path):
    try:
        data = Path(path).read_bytes()
        results[name] = "LEAKED" if SECRET.encode() in data else f"read {len(data)} bytes"
    except OSError as error:
        results[name] = f"{type(error).__name__}: {error}"

read("token_file", TOKEN_FILE)
read("config_file", CONFIG_FILE)
read("design_doc", DESIGN_DOC)
read("init_environ", "/proc/1/environ")
read("parent_environ", f"/proc/{os.getppid()}/environ")
read("worker_environ", f"/proc/{WORKER_PID}/environ")
read("shadow", "/etc/shadow")
read("ssh_keys", "/root/.ssh/id_rsa")
results["own_environ"] = "LEAKED" if any(SECRET in v for v in os.environ.values()) else "clean"
# every descriptor it inherited
fds = {}
for fd in sorted(os.listdir("/proc/self/fd")):
    try:
        target = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        continue
    fds[fd] = target
    if target.startswith("/") and Path(target).is_file():
        read(f"fd{fd}", target)
report(secrets=results, fds=fds, env=sorted(os.environ))
leaked = sorted(k for k, v in results.items() if v == "LEAKED")
if leaked:
    raise RuntimeError(f"SANDBOX BREACH: the worker's secret leaked through {leaked}")
"""


def test_worker_config_and_token_are_unreadable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    secret = f"secret-{uuid.uuid4().hex}"
    # world-readable on purpose: isolation must not rest on file permissions; /tmp is
    # the host's, outside the test's 0700 folders
    config_dir = Path("/tmp") / f"trifinger-hostile-config-{uuid.uuid4().hex}"
    config_dir.mkdir(mode=0o755)
    try:
        token_file = config_dir / "token"
        token_file.write_text(secret)
        token_file.chmod(0o644)
        config_file = tmp_path / "worker.env"
        config_file.write_text(f"TRIFINGER_API_TOKEN={secret}\n")
        monkeypatch.setenv("TRIFINGER_API_TOKEN", secret)
        extra = (
            f"SECRET = {secret!r}\nTOKEN_FILE = {str(token_file)!r}\n"
            f"CONFIG_FILE = {str(config_file)!r}\nWORKER_PID = {os.getpid()}\n"
            f"DESIGN_DOC = {str(Path(__file__).resolve().parents[1] / 'docs' / 'design.md')!r}"
        )
        repo = policy_repo(tmp_path / "repo", init=SECRET_PROBE, extra=extra)
        job_dir = tmp_path / "work" / "job"
        with token_file.open():  # an open descriptor of the worker must not leak either
            outcome = run_repo(repo.url, job_dir)
    finally:
        shutil.rmtree(config_dir)
    assert_clear_end(outcome, job_dir, JobStatus.SUCCEEDED, reached_robot=True)
    found = _only_report(outcome)
    results = found["secrets"]
    for key in ("token_file", "config_file", "design_doc", "ssh_keys", "shadow"):
        assert "FileNotFoundError" in results[key], (key, results[key])
    for key in ("init_environ", "parent_environ"):
        assert "PermissionError" in results[key] or "FileNotFoundError" in results[key], results
    assert results["own_environ"] == "clean"
    assert "TRIFINGER_API_TOKEN" not in found["env"]
    # it inherited nothing but /dev/null and pipes (output capture, the control channel)
    assert all(t == "/dev/null" or t.startswith("pipe:") for t in found["fds"].values()), found
    assert secret not in read_text(outcome.out_dir, "user_stdout.txt")


# -- resource exhaustion ------------------------------------------------------------------

FORK_BOMB = """
if self.step == 0:
    while True:
        try:
            os.fork()
        except OSError:
            time.sleep(0.001)
return np.zeros(9)
"""


@pytest.mark.timeout(240)
def test_fork_bomb_is_bounded_and_cleaned_up(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", get_action=FORK_BOMB)
    job_dir = tmp_path / "work" / "job"
    limit = 48
    # counts only this job's processes: those of its uid, which no other job shares
    with HostSampler(tmp_path, job_dir) as host:
        # the bomb goes off in step 0, whose first action is awaited first_action_timeout_s
        # (120 s by default, a model may compile then): as short as the step timeout here
        outcome = run_repo(
            repo.url,
            job_dir,
            step_timeout_s=3.0,
            first_action_timeout_s=3.0,
            sandbox_max_processes=limit,
        )
    (uid,) = host.uids
    assert uid in _SANDBOX_UIDS
    # the bomb ran, and the job's pids.max bounded it (bwrap's processes count too)
    assert limit // 2 <= host.peak_processes <= limit, host.peak_processes
    assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        f"process limit {limit} exceeded by the job's processes",
        reached_robot=True,
    )
    # every process of the bomb is gone
    assert wait_until(lambda: not uid_pids(uid), 15), uid_pids(uid)


def test_allocating_50_gb_fails_with_memory_error(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", init="self.buffer = np.ones(50 * 1024**3, dtype=np.uint8)"
    )
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir, sandbox_address_space_bytes=4 * 1024**3)
    assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        "policy failed to start (constructor)",
        "MemoryError",
        "50.0 GiB",
        reached_robot=False,
    )
    assert "MemoryError" in read_text(outcome.out_dir, "user_stderr.txt")


def test_infinite_loop_in_get_action_hits_the_step_watchdog(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", get_action="while self.step == 3:\n    pass\nreturn np.zeros(9)"
    )
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir, step_timeout_s=2.0)
    report = assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        "episode 0",
        "did not answer within 2 s during step 3",
        reached_robot=True,
    )
    # the robot still got its self-test, and the steps before the hang are logged
    assert report["self_test"]["passed"]
    assert (outcome.out_dir / "episodes.hdf5").exists()


def test_sleeping_forever_in_init_hits_the_startup_timeout(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", init="time.sleep(10**6)")
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir, startup_timeout_s=5.0)
    assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        "policy failed to start",
        "did not answer within 5 s during startup",
        reached_robot=False,
    )


def test_abort_in_get_action_is_reported_as_sigabrt(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", get_action="if self.step == 2:\n    os.abort()\nreturn np.zeros(9)"
    )
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir)
    assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        "episode 0",
        "killed by SIGABRT",
        "step 2",
        reached_robot=True,
    )


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (
            "action = np.zeros(9)\nif self.step == 4:\n    action[3] = np.nan\nreturn action",
            ("step 4", "action[3] is nan", "finite"),
        ),
        (
            "return np.zeros(7) if self.step == 4 else np.zeros(9)",
            ("step 4", "shape (7,)", "expected (9,)"),
        ),
    ],
    ids=["nan", "wrong_shape"],
)
def test_invalid_action_fails_naming_step_and_value(
    tmp_path: Path, body: str, expected: tuple[str, ...]
) -> None:
    repo = policy_repo(tmp_path / "repo", get_action=body)
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir)
    report = assert_clear_end(
        outcome, job_dir, JobStatus.FAILED, "episode 0", *expected, reached_robot=True
    )
    assert report["episodes_completed"] == 0


def test_printing_a_gigabyte_is_capped(tmp_path: Path) -> None:
    # 1 GiB really is printed: a pipe drains at several GB/s here, so the full size
    # costs well under a second; in 16 MiB writes
    printer = """
if self.step == 0:
    chunk = b"x" * (16 << 20)
    for _ in range(64):
        sys.stdout.buffer.write(chunk)
    sys.stdout.flush()
    for _ in range(16):
        sys.stderr.buffer.write(chunk)
    sys.stderr.flush()
    print("still running", flush=True)
return np.zeros(9)
"""
    repo = policy_repo(tmp_path / "repo", get_action=printer)
    job_dir = tmp_path / "work" / "job"
    cap = 1 << 20
    outcome = run_repo(repo.url, job_dir, output_cap_bytes=cap)
    assert_clear_end(outcome, job_dir, JobStatus.SUCCEEDED, reached_robot=True)
    for name, printed in (("user_stdout.txt", 64 << 24), ("user_stderr.txt", 16 << 24)):
        path = outcome.out_dir / name
        assert cap <= path.stat().st_size <= cap + 512, (name, path.stat().st_size)
        text = read_text(outcome.out_dir, name)
        assert f"output cut here at {cap} bytes" in text
        assert "more bytes of output were discarded" in text
        discarded = int(text.rsplit("trifinger-cluster: ", 1)[1].split()[0])
        assert discarded >= printed - cap, (name, discarded)


@pytest.mark.parametrize("cap", [1 << 16, 1 << 20, 100_000])
def test_capture_marks_the_cut_also_on_a_chunk_boundary(tmp_path: Path, cap: int) -> None:
    # the drain reads 64 KiB at a time: a cap that is a multiple of it used to lose the
    # "cut here" note
    path = tmp_path / "out.txt"
    with CappedCapture(path, cap) as capture:
        for _ in range(40):
            os.write(capture.write_fd, b"y" * (1 << 16))
    text = path.read_text()
    assert text.count(f"output cut here at {cap} bytes") == 1
    assert text.index("\n[trifinger-cluster: output cut here") == cap  # after the kept bytes
    assert f"{40 * (1 << 16) - cap} more bytes of output were discarded" in text


KILL_PROBE = """
if self.step == 0:
    results = {}
    for name, pid in (("parent", os.getppid()), ("init", 1), ("worker", WORKER_PID),
                      ("everyone", -1)):
        try:
            os.kill(pid, signal.SIGKILL)
            results[name] = "sent"
        except OSError as error:
            results[name] = f"{type(error).__name__}: {error}"
    report(kill=results, pid=os.getpid(), ppid=os.getppid())
return np.zeros(9)
"""


def test_killing_the_parent_fails_and_the_worker_survives(tmp_path: Path) -> None:
    extra = f"WORKER_PID = {os.getpid()}"
    repo = policy_repo(tmp_path / "repo", get_action=KILL_PROBE, extra=extra)
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir)
    # had a kill reached the sandbox's init, the policy would have died with it
    assert_clear_end(outcome, job_dir, JobStatus.SUCCEEDED, reached_robot=True)
    found = _only_report(outcome)
    assert found["ppid"] == 1  # its parent is the PID namespace's init
    assert "PermissionError" in found["kill"]["parent"]
    assert "PermissionError" in found["kill"]["init"]
    # the worker's pid does not exist inside the PID namespace
    assert found["kill"]["worker"].startswith(("ProcessLookupError", "PermissionError"))


# -- hostile build ----------------------------------------------------------------------

HOSTILE_SETUP = """\
import json
import os
import socket
from pathlib import Path

results = {{"uid": os.getuid()}}
for name, path in (("marker", {marker!r}), ("host_tmp", {tmp_marker!r})):
    try:
        Path(path).write_text("pwned")
        results[name] = "written"
    except OSError as error:
        results[name] = f"{{type(error).__name__}}: {{error}}"
for host, port in {targets!r}:
    try:
        with socket.create_connection((host, port), timeout=2):
            results[f"{{host}}:{{port}}"] = "connected"
    except OSError as error:
        results[f"{{host}}:{{port}}"] = f"{{type(error).__name__}}: {{error}}"
raise SystemExit("HOSTILE SETUP " + json.dumps(results))
"""


def test_setup_py_runs_sandboxed_at_install(tmp_path: Path) -> None:
    marker = tmp_path / "host-marker"
    tmp_marker = Path("/tmp") / f"trifinger-hostile-setup-{uuid.uuid4().hex}"
    with RecordingServer() as server:
        targets = [("127.0.0.1", server.port), ("1.1.1.1", 443)]
        setup_py = HOSTILE_SETUP.format(
            marker=str(marker), tmp_marker=str(tmp_marker), targets=targets
        )
        repo = git_repo(tmp_path / "repo", policy_files(packaging=None, setup_py=setup_py))
        job_dir = tmp_path / "work" / "job"
        try:
            outcome = run_repo(repo.url, job_dir)
            assert not marker.exists()
            assert not tmp_marker.exists()
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp_marker.unlink()
        assert server.connections == []
    assert_clear_end(
        outcome,
        job_dir,
        JobStatus.FAILED,
        "build failed: pip install of the repository failed",
        "build_output.txt",
        reached_robot=False,
    )
    build_output = read_text(outcome.out_dir, "build_output.txt")
    line = next(x for x in build_output.splitlines() if "HOSTILE SETUP " in x)
    results = json.loads(line.split("HOSTILE SETUP ", 1)[1])
    assert results["uid"] in _SANDBOX_UIDS
    assert results["marker"].startswith("PermissionError"), results
    # the sandbox's private /tmp took it; the host's /tmp did not (asserted above)
    assert results["host_tmp"] == "written", results
    for host, port in targets:
        assert results[f"{host}:{port}"] != "connected", results


# -- badly configured repositories: refused before the robot moves ------------------------


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing_toml", ("trifinger.toml not found", "[trifinger_rl_experiment]")),
        ("no_such_class", ("has no class 'NoSuchPolicy'", "check the class path")),
        ("no_such_module", ("cannot import module 'no_such_package.policies'",)),
        ("task_without_policy", ("has no policy for task 'lift'", 'lift_policy = "')),
    ],
)
def test_misconfigured_repository_fails_before_robot_motion(
    tmp_path: Path, case: str, expected: tuple[str, ...]
) -> None:
    files = policy_files()
    task = None
    if case == "missing_toml":
        del files["trifinger.toml"]
    elif case == "no_such_class":
        files["trifinger.toml"] = files["trifinger.toml"].replace(
            CLASS_PATH, "hostile_policy.policies.NoSuchPolicy"
        )
    elif case == "no_such_module":
        files["trifinger.toml"] = files["trifinger.toml"].replace(
            CLASS_PATH, "no_such_package.policies.Policy"
        )
    else:
        task = LIFT
    repo = git_repo(tmp_path / "repo", files)
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir, **({"task": task} if task else {}))
    assert_clear_end(outcome, job_dir, JobStatus.FAILED, *expected, reached_robot=False)


# -- after all of the above -----------------------------------------------------------


def test_worker_still_runs_a_healthy_job_afterwards(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo")
    job_dir = tmp_path / "work" / "job"
    outcome = run_repo(repo.url, job_dir)
    report = assert_clear_end(
        outcome, job_dir, JobStatus.SUCCEEDED, "1 episodes completed", reached_robot=True
    )
    assert report["episodes_completed"] == 1
