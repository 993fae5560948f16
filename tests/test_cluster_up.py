"""``trifinger-cluster up`` end to end, on its embedded defaults only: SQLite, a broker that
needs no daemon (kombu's SQLAlchemy transport on a SQLite file) and no Redis.

The command runs as a subprocess, as a user would start it; the bundled example policy
(``examples/torchscript_mlp``) is submitted over HTTP from a ``file://`` git repository,
runs on a simulated robot, and its results are downloaded. Then the ``up`` process is
stopped with a signal and none of its processes may be left behind.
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
from live_cluster import free_port, wait_for

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "torchscript_mlp"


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
