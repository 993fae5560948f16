"""Episode videos end to end on a live cluster: Redis, uvicorn, the dispatcher and a
real ``trifinger-worker`` process on the simulator. A Push job of the bundled scripted
policy (which pushes the cube) ends ``succeeded`` first; the robot then renders a video
per episode and uploads them as the attempt's artifacts, and the job says ``ready``.
Each video is decoded: H.264, its size, its frame count, and the cube visibly leaves
where it started, toward the goal.

The renderer runs at normal priority here (``TRIFINGER_WORKER_VIDEO_PRIORITY``): an
idle-class process may wait for minutes on a machine other tests keep busy.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import pytest
from live_cluster import Cluster, RedisServer, start_cluster, wait_for
from policies import scripted_push_repo
from typer.testing import CliRunner

from trifinger_cluster.client.cli import app
from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.policy_interface.tasks import CUBE_WIDTH_M
from trifinger_cluster.worker.episode_video import (
    HEADER_HEIGHT,
    STEPS_PER_SECOND,
    TILE_SIZE,
    ArenaScene,
    episode_states,
    frame_size,
    frame_steps,
)

ROBOT = "sim-video-1"
#: a third of a Push episode each: in how many of them the cube moves more than its
#: width differs with the CPU's BLAS kernel (3 of 6 here), so there are six
N_EPISODES = 6
STEPS = 250
#: half the default frame rate: the renderer's time goes into frames (~0.5 s each on 2
#: cores), and what the test checks (codec, size, frame count, the cube leaving its
#: place) does not depend on the rate
FPS = 5.0


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.setenv("COLUMNS", "250")


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    worker_env = {
        "TRIFINGER_WORKER_RENDER_VIDEOS": "true",
        "TRIFINGER_WORKER_VIDEO_PRIORITY": "normal",
        "TRIFINGER_WORKER_VIDEO_FPS": str(FPS),
        "TRIFINGER_WORKER_REALTIME_GATE_FILE": str(tmp_path / "realtime.lock"),
    }
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(
            tmp_path / "cluster", redis.url, robots=[ROBOT], worker_env=worker_env
        ) as found,
    ):
        yield found


def download(cluster: Cluster, job_id: int, name: str, folder: Path) -> Path:
    response = cluster.client().get(f"/api/v1/jobs/{job_id}/artifacts/{name}")
    assert response.status_code == 200, response.text
    path = folder / name
    path.write_bytes(response.content)
    return path


def decoded(path: Path) -> tuple[str, int, int, list[np.ndarray]]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        context = stream.codec_context
        return context.name, context.width, context.height, frames


def test_a_push_job_comes_back_with_a_watchable_video_per_episode(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = scripted_push_repo(tmp_path / "policy")
    job_id = cluster.submit(str(repo), n_episodes=N_EPISODES, episode_length=STEPS)
    job = cluster.wait_state(job_id, {"succeeded"}, timeout=300)
    # the job is final before its videos exist
    assert job["video_state"] in ("pending", "rendering")
    assert not [a for a in cluster.artifacts(job_id) if a["name"].endswith(".mp4")]

    job = wait_for(
        lambda: (j := cluster.job(job_id))["video_state"] in ("ready", "unavailable") and j,
        300,
        "the videos",
        interval=1.0,
    )
    assert job["video_state"] == "ready", (job["video_message"], cluster.worker_tail())
    assert job["video_message"] == f"{N_EPISODES} episode videos"
    artifacts = {a["name"]: a for a in cluster.artifacts(job_id)}
    names = [f"episode-{i:03d}.mp4" for i in range(N_EPISODES)]
    assert set(names) <= set(artifacts)
    assert all(artifacts[n]["attempt"] == 1 and len(artifacts[n]["sha256"]) == 64 for n in names)

    log = read_episodes(download(cluster, job_id, "episodes.hdf5", tmp_path), images=False)
    width, height = frame_size()
    expected_frames = math.ceil(STEPS * FPS / STEPS_PER_SECOND)
    closer = moved = 0
    with ArenaScene() as scene:
        for i, name in enumerate(names):
            codec, w, h, frames = decoded(download(cluster, job_id, name, tmp_path))
            assert (codec, w, h) == ("h264", width, height)
            assert len(frames) == expected_frames
            states = episode_states(log, i)
            shown = frame_steps(states.n_steps, FPS)
            first, last = states.cube_positions[shown[0]], states.cube_positions[shown[-1]]
            goal = states.goal_position
            closer += np.linalg.norm(last - goal) < np.linalg.norm(first - goal) - 0.01
            if np.linalg.norm(last - first) < CUBE_WIDTH_M:
                continue  # this episode's cube moved less than its width: little to see
            # where the cube stood at the start, the first frame shows it and the last
            # does not: it visibly moved (in at least one camera's tile, below the header)
            changes = []
            for camera in range(3):
                u, v = scene.project(camera, first[None, :])[0].round().astype(int)
                u += camera * TILE_SIZE
                rows = slice(HEADER_HEIGHT + v - 6, HEADER_HEIGHT + v + 6)
                columns = slice(u - 6, u + 6)
                before = frames[0][rows, columns].astype(np.int16)
                after = frames[-1][rows, columns].astype(np.int16)
                changes.append(float(np.abs(before - after).mean()))
            assert max(changes) > 20, f"episode {i}: its cube's start looks the same {changes}"
            moved += 1
    # in how many episodes the push gets there differs with the CPU's BLAS kernel; the
    # videos must show it in each one that moved, and some did
    assert closer >= 1, f"the cube got closer to the goal in {closer} episodes"
    assert moved >= 1, f"the cube moved more than its width in {moved} episodes"

    timeline = cluster.client().get(f"/api/v1/jobs/{job_id}/timeline").json()["entries"]
    assert [e["state"] for e in timeline if e["kind"] == "video"] == ["rendering", "ready"]
    assert "event=videos_ready" in cluster.worker_log_text(ROBOT)
    # the spool is emptied once the server has every video
    assert not list((cluster.work_dir(ROBOT) / "videos").glob("*/job-*"))


def renderers_of(job_dir: Path) -> list[int]:
    """The renderer processes working on a spooled job's log (this test's only)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            command = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"trifinger_cluster.worker.video_render" in command and any(
            str(job_dir).encode() in part for part in command
        ):
            found.append(int(proc.name))
    return found


def test_videos_survive_a_killed_worker_and_a_robot_may_render_none(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = scripted_push_repo(tmp_path / "policy")
    job_id = cluster.submit(str(repo), n_episodes=3, episode_length=150)
    cluster.wait_state(job_id, {"succeeded"}, timeout=300)
    wait_for(lambda: cluster.job(job_id)["video_state"] == "rendering", 120, "rendering")
    spool = cluster.work_dir(ROBOT) / "videos"
    wait_for(lambda: renderers_of(spool), 60, "the renderer process")

    # kill -9 mid-render: the renderer dies with its worker, the spool stays on disk
    cluster.kill_worker(ROBOT)
    wait_for(lambda: not renderers_of(spool), 10, "the renderer to die with its worker")
    assert list(spool.glob("*/job-*"))
    cluster.start_worker(ROBOT)
    job = wait_for(
        lambda: (j := cluster.job(job_id))["video_state"] in ("ready", "unavailable") and j,
        300,
        "the videos after the restart",
        interval=1.0,
    )
    assert (job["video_state"], job["video_message"]) == ("ready", "3 episode videos")
    names = {a["name"] for a in cluster.artifacts(job_id)}
    assert {f"episode-{i:03d}.mp4" for i in range(3)} <= names

    # the robot's own switch: its jobs' videos are unavailable, and it says why
    cluster.stop_worker(ROBOT)
    cluster.start_worker(ROBOT, env={"TRIFINGER_WORKER_RENDER_VIDEOS": "false"})
    other = cluster.submit(str(repo), n_episodes=1, episode_length=20)
    cluster.wait_state(other, {"succeeded"}, timeout=300)
    job = wait_for(
        lambda: (j := cluster.job(other))["video_state"] == "unavailable" and j, 60, "unavailable"
    )
    assert (
        job["video_message"]
        == f"robot {ROBOT} renders no videos (its worker's render_videos setting)"
    )
    assert not [a for a in cluster.artifacts(other) if a["name"].endswith(".mp4")]

    # asked for later, the videos of that old job come from a robot that renders them
    cluster.stop_worker(ROBOT)
    cluster.start_worker(ROBOT)
    env = {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens["alice"]}
    asked = CliRunner().invoke(
        app, ["videos", str(other), "--wait", "--timeout", "120"], env=env, catch_exceptions=False
    )
    assert asked.exit_code == 0, asked.output
    assert f"job {other}: videos ready (1 episode video)" in asked.stdout
    assert "episode-000.mp4" in {a["name"] for a in cluster.artifacts(other)}
