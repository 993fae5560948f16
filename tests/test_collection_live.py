"""Small data-collection campaigns on a live cluster, driven by ``trifinger-submit`` as a
researcher would: ``collect create``, ``collect status --wait``, ``dataset build``, then
the field's own loader on the result, compared with every job's own ``episodes.hdf5``.

Real parts only: redis-server, the API under uvicorn, the dispatcher, two
``trifinger-worker serve`` processes on the simulator (fast clock), the bundled scripted
policy in a git repository. Push: 3 jobs x 2 episodes of a third of the full length with the
paper's weak noise (0.2 Nm every 8 steps). Lift: 3 jobs x 2 short episodes with camera
images. (Full-length episodes are run in ``test_run_job`` and ``test_job``; a dataset's
layout does not depend on the length.)
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from live_cluster import Cluster, RedisServer, start_cluster
from policies import scripted_push_repo
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app
from trifinger_cluster.datasets import camera_images
from trifinger_cluster.datasets.episode_log import EpisodesLog, read_episodes
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.tasks import STEP_SECONDS, TORQUE_LIMIT_NM

#: the reward (1 at the goal, ~0.18 at 10 cm, the paper's kernel) rose this much over an
#: episode: the cube was pushed a few cm towards its goal
PUSHED_CLOSER = 0.05
ROBOTS = ["sim-coll-1", "sim-coll-2"]
EPISODES_PER_JOB = 2
TARGET = 6  # 3 jobs: the top-up gives one robot a second job
#: one job per robot: the images of two jobs are merged (rendering is slow, see below)
LIFT_TARGET = 4
PUSH_NOISE = (0.2, 8)
#: a third of a Push episode: the scripted policy reaches the cube and pushes it by then
PUSH_STEPS = 250
# rendering the cameras is slow (~0.4 s a camera, 3 cameras at 10 Hz: a 100-step episode
# took 26-30 s): a second of Lift, 10 frames and the 2 before the first step, is enough to
# check how steps map to frames
LIFT_STEPS = 50


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.setenv("COLUMNS", "250")


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(tmp_path / "cluster", redis.url, robots=ROBOTS, users=["alice"]) as found,
    ):
        yield found


def run(cluster: Cluster, *args: str) -> Result:
    env = {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens["alice"]}
    return CliRunner().invoke(app, list(args), env=env, catch_exceptions=False)


def run_json(cluster: Cluster, *args: str) -> Any:
    result = run(cluster, *args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def head_commit(repo: Path) -> str:
    done = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "HEAD"], check=True, capture_output=True, text=True
    )
    return done.stdout.strip()


def collect(
    cluster: Cluster, name: str, repo: Path, *options: str, target: int = TARGET
) -> dict[str, Any]:
    """Create the collection, wait for it to finish, return its status."""
    created = run_json(
        cluster,
        "collect", "create", name, "--repo", f"file://{repo}@{head_commit(repo)}",
        "--episodes", str(target), "--episodes-per-job", str(EPISODES_PER_JOB),
        "--robots", ",".join(ROBOTS), "--clock", "fast", *options,
    )  # fmt: skip
    # one job per robot at a time
    assert len(created["jobs"]) == len(ROBOTS)
    assert {j["robot"] for j in created["jobs"]} == set(ROBOTS)
    waited = run(cluster, "collect", "status", name, "--wait", "--timeout", "900")
    assert waited.exit_code == 0, waited.output
    status: dict[str, Any] = run_json(cluster, "collect", "status", name)
    assert status["state"] == "finished", status
    assert [j["use"] for j in status["jobs"]] == ["counted"] * (target // EPISODES_PER_JOB)
    assert all(j["self_test_passed"] for j in status["jobs"])
    return status


def job_logs(cluster: Cluster, status: dict[str, Any], folder: Path) -> list[EpisodesLog]:
    """Every job's own episode log, downloaded as a researcher would, in job order."""
    logs = []
    for job in status["jobs"]:
        target = folder / str(job["job_id"])
        done = run(
            cluster, "download", str(job["job_id"]), "--only", "episodes.hdf5", "--to", str(target)
        )
        assert done.exit_code == 0, done.output
        log = read_episodes(target / "episodes.hdf5")
        assert log.end == [EpisodeEnd.COMPLETED] * EPISODES_PER_JOB
        logs.append(log)
    return logs


def build(cluster: Cluster, name: str, out: Path) -> dict[str, Any]:
    built = run_json(cluster, "dataset", "build", name, "--out", str(out))
    dataset: dict[str, Any] = built["dataset"]
    assert dataset["state"] == "ready"
    assert {p.name for p in out.iterdir()} == {"card", "minari", f"{name}.hdf5", f"{name}.zarr"}
    return dataset


def concatenated(logs: list[EpisodesLog], name: str) -> np.ndarray:
    return np.concatenate([getattr(log, name) for log in logs])


def test_a_push_collection_with_weak_noise_is_read_by_the_fields_loader(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = scripted_push_repo(tmp_path / "scripted-push")
    status = collect(
        cluster, "push-sim-weak", repo,
        "--task", "push", "--noise", "{:g}:{:d}".format(*PUSH_NOISE),
        "--episode-length", str(PUSH_STEPS),
    )  # fmt: skip
    assert status["action_noise"] == {"std_nm": 0.2, "period_steps": 8}
    progress = status["progress"]
    assert (progress["episodes"], progress["transitions"]) == (TARGET, TARGET * PUSH_STEPS)
    assert progress["hours"] == pytest.approx(TARGET * PUSH_STEPS * STEP_SECONDS / 3600)
    logs = job_logs(cluster, status, tmp_path / "jobs")

    # the noise came from the worker: applied = clip(policy + noise), noise held 8 steps
    amplitude, period = PUSH_NOISE
    noise_values = []
    for log in logs:
        assert log.policy_actions is not None
        for i in range(log.n_episodes):
            steps = log.steps_of(i)
            applied, policy = log.actions[steps], log.policy_actions[steps]
            inside = np.abs(applied) < np.float32(TORQUE_LIMIT_NM)
            noise = np.where(inside, applied - policy, np.nan)
            blocks = noise[: len(noise) // period * period].reshape(-1, period, 9)
            spread = np.nanmax(blocks, axis=1) - np.nanmin(blocks, axis=1)
            assert np.all(np.nan_to_num(spread) < 1e-5), "the noise changed within a block"
            noise_values.append(noise[inside])
    # 6 episodes x 32 blocks x 9 joints = 1,728 independent draws: the sample std's
    # standard error is ~0.2 / sqrt(2 * 1728) = 0.0034 Nm, so 10 % of 0.2 Nm is ~6 of
    # them (clipping trims only the tails a little)
    assert np.std(np.concatenate(noise_values)) == pytest.approx(amplitude, rel=0.1)

    # every job meets fresh goals, also on the same robot
    goals = concatenated(logs, "goal_position")
    assert len({tuple(g) for g in goals.round(6)}) == TARGET

    out = tmp_path / "dataset"
    dataset = build(cluster, "push-sim-weak", out)
    assert (dataset["episodes"], dataset["transitions"]) == (TARGET, TARGET * PUSH_STEPS)
    env = gym.make(
        "trifinger-cube-push-sim-weak-n-expert-v0",
        disable_env_checker=True,
        data_dir=tmp_path / "d",
    ).unwrapped
    zarr_path = out / "push-sim-weak.zarr"
    merged = env.get_dataset(zarr_path=zarr_path, clip=False)
    for name in ("observations", "actions", "rewards", "timeouts"):
        np.testing.assert_array_equal(merged[name], concatenated(logs, name), err_msg=name)
    assert env.get_dataset_stats(zarr_path=zarr_path) == {
        "n_timesteps": TARGET * PUSH_STEPS,
        "obs_size": logs[0].observations.shape[1],
        "action_size": 9,
    }
    # the cube really moved: in some episode the policy brought it closer to its goal
    # than it started (by how much, and in how many episodes, a contact-rich push
    # decides differently on another CPU or BLAS kernel)
    rewards = merged["rewards"].reshape(TARGET, PUSH_STEPS)
    rose = rewards.max(axis=1) - rewards[:, 0]
    assert rose.max() > PUSHED_CLOSER, rose

    import minari

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
        episodes = list(minari.load_dataset("push-sim-weak-v0").iterate_episodes())
    assert len(episodes) == TARGET
    np.testing.assert_array_equal(episodes[0].actions, logs[0].actions[logs[0].steps_of(0)][:-1])

    stats = json.loads((out / "card" / "stats.json").read_text(encoding="utf-8"))
    card = (out / "card" / "README.md").read_text(encoding="utf-8")
    assert stats["n_episodes"] == TARGET
    for job in status["jobs"]:
        assert str(job["job_id"]) in card  # the provenance of every episode
    assert "0.2" in card  # the noise is in the card's metadata


def test_a_lift_collection_with_camera_images_is_read_by_the_fields_loader(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = scripted_push_repo(tmp_path / "scripted")  # its Lift policy holds still
    status = collect(
        cluster,
        "lift-sim-images",
        repo,
        "--task", "lift", "--images", "--episode-length", str(LIFT_STEPS),
        target=LIFT_TARGET,
    )  # fmt: skip
    logs = job_logs(cluster, status, tmp_path / "jobs")
    assert all(log.has_images and log.images for log in logs)

    out = tmp_path / "dataset"
    build(cluster, "lift-sim-images", out)
    env = gym.make(
        "trifinger-cube-lift-sim-expert-image-v0",
        disable_env_checker=True,
        data_dir=tmp_path / "d",
    ).unwrapped
    zarr_path = out / "lift-sim-images.zarr"
    merged = env.get_dataset(zarr_path=zarr_path, clip=False)
    for name in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(merged[name], concatenated(logs, name), err_msg=name)

    # each step's images: the frame its observation showed, in the job's own log
    frames = []
    all_images: list[bytes] = []
    index = []
    for log in logs:
        assert log.images is not None and log.obs_to_image_index is not None
        for k in log.obs_to_image_index:
            frames.append(
                np.stack([camera_images.decode_image(im) for im in log.images[k : k + 3]])
            )
        index.append(log.obs_to_image_index + len(all_images))
        all_images += log.images
    assert merged["images"].shape == (LIFT_TARGET * LIFT_STEPS, 3, 3, 270, 270)
    np.testing.assert_array_equal(merged["images"], np.stack(frames))
    steps = np.arange(LIFT_TARGET * LIFT_STEPS)
    np.testing.assert_array_equal(
        env.convert_timestep_to_image_index(steps, zarr_path=zarr_path), np.concatenate(index)
    )
    stats = env.get_image_stats(zarr_path=zarr_path)
    assert stats["n_images"] == len(all_images) and stats["n_cameras"] == 3
    first_frame = env.get_image_data(rng=(0, 3), zarr_path=zarr_path)
    np.testing.assert_array_equal(first_frame[0], frames[0])
    # the fingers and the camera noise make the frames differ over an episode
    assert not np.array_equal(frames[0], frames[LIFT_STEPS - 1])
