"""``trifinger-cluster up`` end to end, on its embedded defaults only: SQLite, a broker that
needs no daemon (kombu's SQLAlchemy transport on a SQLite file) and no Redis.

The command runs as a subprocess, as a user would start it; the bundled example policy
(``examples/torchscript_mlp``) is submitted over HTTP from a ``file://`` git repository,
runs on a simulated robot, and its results are downloaded. Then the ``up`` process is
stopped with a signal and none of its processes may be left behind.

No token it issues may appear on any command line of the host: ``/proc/PID/cmdline`` is
readable by every local user (``ps``). The workers get their robot's token in their
environment (``/proc/PID/environ`` is readable only by their user and root), each only its
own.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import httpx
import pytest
from hostile_repos import git_repo
from live_cluster import wait_for
from served_app import free_port

from trifinger_cluster.worker.robot_token import ConfigurationError, read_token_file

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "torchscript_mlp"
WORKER_CLI = Path(sys.executable).with_name("trifinger-worker")
ROBOT_TOKEN_ENV = "TRIFINGER_WORKER_ROBOT_TOKEN"


def _children_of() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            text = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(text[text.rindex(")") + 2 :].split()[1])
        tree.setdefault(ppid, []).append(int(entry.name))
    return tree


def descendants(pid: int) -> set[int]:
    tree = _children_of()
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in tree.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2 :].split()[0] != "Z"


def cmdlines() -> dict[int, bytes]:
    """Every process's command line, as any local user can read it."""
    found: dict[int, bytes] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                found[int(entry.name)] = (entry / "cmdline").read_bytes()
            except OSError:
                continue
    return found


def environ(pid: int) -> dict[str, str]:
    data = Path(f"/proc/{pid}/environ").read_bytes()
    pairs = (item.partition(b"=") for item in data.split(b"\0") if item)
    return {key.decode(errors="replace"): value.decode(errors="replace") for key, _, value in pairs}


def tokens_on_command_lines(tokens: list[str]) -> list[tuple[int, str]]:
    """(pid, command line) of every process of the host whose arguments hold a token."""
    needles = [token.encode() for token in tokens]
    return [
        (pid, line.replace(b"\0", b" ").decode(errors="replace"))
        for pid, line in cmdlines().items()
        if any(needle in line for needle in needles)
    ]


def issued_tokens(process: subprocess.Popen[str], admin_token: str) -> dict[int, str]:
    """The robot tokens 'up' issued, by worker pid (read from each worker's environment);
    checks on the way that no other child of 'up' has one."""
    workers: dict[int, str] = {}
    others: list[int] = []
    for pid in descendants(process.pid):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            env = environ(pid)
        except OSError:
            continue
        if any(arg.endswith(b"trifinger-worker") for arg in argv[:2]) and b"serve" in argv:
            workers[pid] = env[ROBOT_TOKEN_ENV]
        else:
            others.append(pid)
            assert ROBOT_TOKEN_ENV not in env, (pid, argv)
    assert len(workers) == 2, workers
    assert len(set(workers.values())) == 2, "each worker has a token of its own"
    assert all(token.startswith("tfr_") for token in workers.values())
    assert admin_token not in workers.values()
    assert len(others) >= 2, others  # the API and the dispatcher
    return workers


def _read_line(process: subprocess.Popen[str], timeout: float) -> str:
    assert process.stdout is not None
    ready, _, _ = select.select([process.stdout], [], [], timeout)
    assert ready, f"no line from 'up' within {timeout:g} s"
    return process.stdout.readline()


def _logs(data_dir: Path) -> str:
    parts = []
    for path in sorted((data_dir / "logs").glob("*.log")):
        tail = path.read_text(errors="replace").splitlines()[-25:]
        parts.append(f"== {path.name}\n" + "\n".join(tail))
    return "\n".join(parts)


@pytest.fixture
def example_repo(tmp_path: Path) -> str:
    target = tmp_path / "torchscript_mlp"
    shutil.copytree(
        EXAMPLE, target, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    )
    return git_repo(target, {}).url


def _sigint_as_in_a_terminal() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def up_process(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], Path, int]]:
    port = free_port()
    data_dir = tmp_path / "data"
    env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith(("TRIFINGER_", "CELERY_"))
    }
    env.update(
        {
            "PYTHONUNBUFFERED": "1",
            "TRIFINGER_WORKER_STARTUP_TIMEOUT_S": "60",
            "TRIFINGER_WORKER_BUILD_TIMEOUT_S": "180",
            "TRIFINGER_WORKER_SANDBOX_MAX_PROCESSES": "64",
        }
    )
    process = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "trifinger-cluster"),
            "up",
            "--robots",
            "2",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "up.stderr").open("wb"),
        text=True,
        start_new_session=True,  # a signal to it is not a signal to the test's group
        # Ctrl-C reaches `up` as it does in a terminal, however the suite was started: a
        # shell's background job (`... &`) passes SIGINT on ignored, and a process
        # started so keeps ignoring it (its SIGTERM is tested below)
        preexec_fn=_sigint_as_in_a_terminal,
    )
    try:
        yield process, data_dir, port
    finally:
        if process.poll() is None:
            for pid in descendants(process.pid):
                os.kill(pid, signal.SIGKILL)
            process.kill()
            process.wait()


def test_up_runs_the_example_policy_and_stops_cleanly(
    up_process: tuple[subprocess.Popen[str], Path, int], example_repo: str, tmp_path: Path
) -> None:
    process, data_dir, port = up_process
    started = time.monotonic()
    line = _read_line(process, 90)
    assert line, f"'up' printed nothing\n{(tmp_path / 'up.stderr').read_text()}"
    info = json.loads(line)
    assert info["url"] == f"http://127.0.0.1:{port}"
    assert info["admin_token"] and info["robots"] == ["sim-1", "sim-2"]
    assert "redis" not in " ".join(str(p) for p in data_dir.iterdir())
    client = httpx.Client(
        base_url=info["url"],
        headers={"Authorization": f"Bearer {info['admin_token']}"},
        timeout=30,
    )

    def robots_idle() -> bool:
        response = client.get("/api/v1/robots")
        assert response.status_code == 200, response.text
        return all(r["state"] == "idle" for r in response.json()["data"])

    try:
        wait_for(robots_idle, 60, "both robots to register")
        tokens = [info["admin_token"], *issued_tokens(process, info["admin_token"]).values()]
        response = client.post(
            "/api/v1/jobs",
            json={
                "repository": example_repo,
                "ref": "main",
                "task": "push",
                "n_episodes": 1,
                "episode_length": 20,
                "clock": "fast",
            },
        )
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]

        def ended() -> dict[str, object] | None:
            assert process.poll() is None, f"'up' exited\n{_logs(data_dir)}"
            # nor while the job runs (git, pip, bubblewrap, the policy)
            assert tokens_on_command_lines(tokens) == []
            job: dict[str, object] = client.get(f"/api/v1/jobs/{job_id}").json()
            return job if job["state"] in {"succeeded", "failed", "cancelled"} else None

        try:
            job = wait_for(ended, 180, f"job {job_id} to end", 0.5)
        except AssertionError as error:
            raise AssertionError(f"{error}\n{_logs(data_dir)}") from None
        assert job["state"] == "succeeded", f"{job}\n{_logs(data_dir)}"
        assert job["robot"] in {"sim-1", "sim-2"}

        results = client.get(f"/api/v1/jobs/{job_id}/artifacts/results.json")
        assert results.status_code == 200, results.text
        assert json.loads(results.content)
        episodes = client.get(f"/api/v1/jobs/{job_id}/artifacts/episodes.hdf5")
        assert episodes.status_code == 200, episodes.text
        (tmp_path / "episodes.hdf5").write_bytes(episodes.content)
        with h5py.File(tmp_path / "episodes.hdf5", "r") as hdf5:
            assert len(hdf5.keys()) > 0
            sizes: list[int] = []
            hdf5.visititems(
                lambda _name, item: (
                    sizes.append(item.shape[0])
                    if isinstance(item, h5py.Dataset) and item.shape
                    else None
                )
            )
            assert 20 in sizes, sizes  # one row per step somewhere
    finally:
        client.close()

    children = descendants(process.pid)
    assert len(children) >= 4, children  # api, dispatcher, two workers
    process.send_signal(signal.SIGINT)
    process.wait(60)
    wait_for(lambda: not any(alive(pid) for pid in children), 10, "every child of 'up' to exit")
    print(f"up: {time.monotonic() - started:.1f} s from start to stopped")


def test_sigterm_stops_up_and_all_its_children(
    up_process: tuple[subprocess.Popen[str], Path, int], tmp_path: Path
) -> None:
    """``kill PID`` (systemd, docker stop) ends the cluster as Ctrl-C does."""
    process, data_dir, _port = up_process
    info = json.loads(_read_line(process, 90))
    with httpx.Client(
        base_url=info["url"], headers={"Authorization": f"Bearer {info['admin_token']}"}
    ) as client:
        wait_for(
            lambda: all(r["state"] == "idle" for r in client.get("/api/v1/robots").json()["data"]),
            60,
            "both robots to register",
        )
    children = descendants(process.pid)
    assert len(children) >= 4, children
    process.send_signal(signal.SIGTERM)
    assert process.wait(60) == 0, (tmp_path / "up.stderr").read_text()
    wait_for(lambda: not any(alive(pid) for pid in children), 10, "every child of 'up' to exit")
    assert (data_dir / "cluster.db").exists()


def test_no_token_it_issued_is_on_any_command_line(
    up_process: tuple[subprocess.Popen[str], Path, int], tmp_path: Path
) -> None:
    process, data_dir, _port = up_process
    info = json.loads(_read_line(process, 90))
    with httpx.Client(
        base_url=info["url"], headers={"Authorization": f"Bearer {info['admin_token']}"}
    ) as client:
        wait_for(
            lambda: all(r["state"] == "idle" for r in client.get("/api/v1/robots").json()["data"]),
            60,
            "both robots to register",
        )
    # their tokens work: both robots registered with them
    workers = issued_tokens(process, info["admin_token"])
    tokens = [info["admin_token"], *workers.values()]
    assert tokens_on_command_lines(tokens) == []
    # in the workers' environments: each has its own robot's token, and no other
    for pid, token in workers.items():
        values = "\0".join(environ(pid).values())
        assert [t for t in workers.values() if t in values] == [token]
    # nor in the logs of 'up' and of its children
    for path in [tmp_path / "up.stderr", *sorted((data_dir / "logs").glob("*.log"))]:
        text = path.read_text(errors="replace")
        assert not any(token in text for token in tokens), path


# -- how 'trifinger-worker serve' takes its token --------------------------------------------


def _serve(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    base = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith(("TRIFINGER_", "CELERY_"))
    }
    return subprocess.run(
        [
            str(WORKER_CLI),
            "serve",
            "--queue",
            "robot.sim-1",
            "--server-url",
            "http://127.0.0.1:9",
            *args,
        ],
        env={**base, "COLUMNS": "300", "NO_COLOR": "1", **env},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_serve_refuses_a_token_on_its_command_line() -> None:
    result = _serve({}, "--robot-token", "tfr_secret")
    assert result.returncode == 2, result.stderr
    message = " ".join(result.stderr.split())
    assert "--robot-token would show the token to every user of this machine" in message
    assert f"set {ROBOT_TOKEN_ENV} or pass --robot-token-file PATH" in message
    assert "--robot-token " not in _serve({}, "--help").stdout  # not offered


def test_serve_without_a_token_says_where_to_put_it() -> None:
    result = _serve({})
    assert result.returncode == 2, result.stderr
    message = " ".join(result.stderr.split())
    assert f"no robot token: set {ROBOT_TOKEN_ENV} or pass --robot-token-file PATH" in message


def test_serve_refuses_a_token_file_others_may_read(tmp_path: Path) -> None:
    token_file = tmp_path / "robot.token"
    token_file.write_text("tfr_secret\n")
    token_file.chmod(0o644)
    result = _serve({}, "--robot-token-file", str(token_file))
    assert result.returncode == 2, result.stderr
    message = " ".join(result.stderr.split())
    assert "is accessible to group or others (mode 0644)" in message
    assert f"chmod 600 {token_file}" in message
    # the same through the environment
    result = _serve({"TRIFINGER_WORKER_ROBOT_TOKEN_FILE": str(token_file)})
    assert result.returncode == 2 and "chmod 600" in result.stderr


def test_token_file_rules(tmp_path: Path) -> None:
    token_file = tmp_path / "robot.token"
    token_file.write_text("  tfr_secret\n")
    token_file.chmod(0o600)
    assert read_token_file(token_file) == "tfr_secret"
    for mode in (0o640, 0o604, 0o620):
        token_file.chmod(mode)
        with pytest.raises(ConfigurationError, match="chmod 600"):
            read_token_file(token_file)
    token_file.chmod(0o600)
    for content in ("", "\n", "tfr_a tfr_b\n", "x" * 5000):
        token_file.write_text(content)
        with pytest.raises(ConfigurationError, match="does not hold one token"):
            read_token_file(token_file)
    with pytest.raises(ConfigurationError, match="cannot read the robot token file"):
        read_token_file(tmp_path / "missing")
    with pytest.raises(ConfigurationError, match="is not a regular file"):
        read_token_file(tmp_path)
