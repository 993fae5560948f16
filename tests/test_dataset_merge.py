"""Jobs' episode logs merged into one dataset that the field's own loader reads unchanged:
``trifinger_rl_datasets``' ``TriFingerDatasetEnv.get_dataset(zarr_path=...)`` and
``get_dataset_stats`` on the Zarr/LMDB store, h5py on the D4RL file; every array compared
with the per-job ``episodes.hdf5`` it came from."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np
import pytest
import trifinger_rl_datasets  # noqa: F401 (registers the dataset environments)
import zarr

from trifinger_cluster.datasets import camera_images as ci
from trifinger_cluster.datasets import merge as merge_module
from trifinger_cluster.datasets.episode_log import EpisodeLogWriter, read_episodes
from trifinger_cluster.datasets.merge import STEP_ARRAYS, EpisodeSource, merge
from trifinger_cluster.datasets.records import CameraRecording, EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.tasks import LIFT, PUSH

OBS_SIZE = 97
STEPS = 40


def record(index: int, rng: np.random.Generator, end: EpisodeEnd) -> EpisodeRecord:
    n = STEPS if end is EpisodeEnd.COMPLETED else STEPS // 3
    t_obs = np.arange(n, dtype=np.int64) * 20
    return EpisodeRecord(
        episode_index=index,
        robot_id=2,
        goal=Goal(position=rng.uniform(-0.1, 0.1, 3), orientation=np.array([0, 0, 0, 1.0])),
        # inside the observation space, so that the loader's clipping changes nothing
        observations=rng.uniform(-0.05, 0.05, size=(n, OBS_SIZE)).astype(np.float32),
        actions=rng.uniform(-0.397, 0.397, size=(n, 9)),
        rewards=rng.uniform(0, 1, size=n),
        achieved=rng.uniform(size=n) > 0.7,
        t_obs=t_obs,
        t_action=t_obs + 10,
        policy_latency_s=np.full(n, 0.002),
        late_ticks=np.zeros(n, np.int32),
        end=end,
        message="",
        duration_s=1.0,
    )


def job_log(path: Path, seed: int, ends: list[EpisodeEnd]) -> Path:
    rng = np.random.default_rng(seed)
    with EpisodeLogWriter(path, PUSH, robot_id=2, obs_size=OBS_SIZE) as writer:
        for index, end in enumerate(ends):
            writer.write_episode(record(index, rng, end))
    return path


@pytest.fixture
def sources(tmp_path: Path) -> list[EpisodeSource]:
    completed = EpisodeEnd.COMPLETED
    plans = [
        [completed, completed, completed],
        [completed, EpisodeEnd.POLICY_ERROR, completed],
        [completed, completed],
    ]
    return [
        EpisodeSource(
            job_log(tmp_path / f"job{j}.hdf5", j, ends),
            job_id=100 + j,
            robot=f"sim-{j}",
            commit=f"{j:040x}",
        )
        for j, ends in enumerate(plans)
    ]


def expected(sources: list[EpisodeSource]) -> dict[str, Any]:
    """The completed episodes of the job logs, concatenated: what the dataset must hold."""
    parts: dict[str, list[np.ndarray]] = {name: [] for name in STEP_ARRAYS}
    ends, jobs, goals = [], [], []
    rows = 0
    for source in sources:
        log = read_episodes(source.path)
        for i in range(log.n_episodes):
            if log.end[i] is not EpisodeEnd.COMPLETED:
                continue
            steps = log.steps_of(i)
            for name in STEP_ARRAYS:
                parts[name].append(getattr(log, name)[steps])
            rows += steps.stop - steps.start
            ends.append(rows - 1)
            jobs.append(source.job_id)
            goals.append(log.goal_position[i])
    arrays: dict[str, Any] = {name: np.concatenate(p) for name, p in parts.items()}
    arrays["episode_ends"] = np.asarray(ends, np.int64)
    arrays["job_id"] = np.asarray(jobs)
    arrays["goal_position"] = np.asarray(goals)
    return arrays


def test_the_reference_loader_reads_the_merged_store_unchanged(
    sources: list[EpisodeSource], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    stats = merge(sources, out, "push-sim-test")
    want = expected(sources)
    assert (stats.n_jobs, stats.n_episodes, stats.n_transitions) == (3, 7, 7 * STEPS)
    assert stats.left_out == {"policy_error": 1}
    assert sorted(p.name for p in out.iterdir()) == [
        "card",
        "minari",
        "push-sim-test.hdf5",
        "push-sim-test.zarr",
    ]
    # the store's file holds its pages, not LMDB's whole address space (no sparse file)
    (store_file,) = (out / "push-sim-test.zarr").iterdir()
    assert store_file.name == "data.mdb" and store_file.stat().st_size < 2**20

    env = gym.make(
        "trifinger-cube-push-sim-expert-v0", disable_env_checker=True, data_dir=tmp_path / "d"
    ).unwrapped
    zarr_path = out / "push-sim-test.zarr"
    # the loader converts to its observation space's dtype (exact for float32 values);
    # its clipping to the observation space is checked apart
    dataset = env.get_dataset(zarr_path=zarr_path, clip=False)
    for name in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(dataset[name], want[name], err_msg=name)
    clipped = env.get_dataset(zarr_path=zarr_path)["observations"]
    space = env.observation_space
    np.testing.assert_array_equal(clipped, np.clip(want["observations"], space.low, space.high))
    store = zarr.LMDBStore(str(zarr_path), readonly=True)
    try:
        root = zarr.open(store=store, mode="r")
        for name in (*STEP_ARRAYS, "episode_ends"):
            assert root[name].dtype == want[name].dtype, name
        np.testing.assert_array_equal(root["episode_ends"][:], want["episode_ends"])
    finally:
        store.close()
    np.testing.assert_array_equal(dataset["timeouts"], want["timeouts"])
    assert dataset["timeouts"].sum() == 7
    stats_ref = env.get_dataset_stats(zarr_path=zarr_path)
    assert stats_ref["n_timesteps"] == 7 * STEPS
    assert (stats_ref["obs_size"], stats_ref["action_size"]) == (OBS_SIZE, 9)
    # a range, as a training loop would load it in parts
    part = env.get_dataset(zarr_path=zarr_path, rng=(STEPS, 3 * STEPS))
    np.testing.assert_array_equal(part["actions"], want["actions"][STEPS : 3 * STEPS])

    with h5py.File(out / "push-sim-test.hdf5") as d4rl:
        for name in (*STEP_ARRAYS, "episode_ends"):
            assert d4rl[name].dtype == want[name].dtype, name
            np.testing.assert_array_equal(d4rl[name][:], want[name], err_msg=name)
        assert d4rl["terminals"].shape == (7 * STEPS,) and not d4rl["terminals"][:].any()
        np.testing.assert_array_equal(d4rl["episodes/job_id"][:], want["job_id"])
        np.testing.assert_array_equal(d4rl["episodes/goal_position"][:], want["goal_position"])
        assert list(d4rl["episodes/robot"].asstr()[:3]) == ["sim-0"] * 3


def test_episodes_span_chunks(
    sources: list[EpisodeSource], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Rows go out in whole chunks: with chunks smaller than an episode, episodes split
    across chunks and the store is still the same data."""
    monkeypatch.setattr(merge_module, "CHUNK_ROWS", 7)
    merge(sources, tmp_path / "out", "small-chunks")
    with h5py.File(tmp_path / "out" / "small-chunks.hdf5") as d4rl:
        assert d4rl["observations"].chunks == (7, OBS_SIZE)
        np.testing.assert_array_equal(d4rl["observations"][:], expected(sources)["observations"])


def test_a_merge_that_fails_leaves_no_dataset(sources: list[EpisodeSource], tmp_path: Path) -> None:
    broken = EpisodeSource(tmp_path / "missing.hdf5", job_id=9, robot="sim-9", commit="0" * 40)
    out = tmp_path / "out"
    with pytest.raises(FileNotFoundError):
        merge([*sources, broken], out, "broken")
    assert list(out.iterdir()) == []


def test_minari_loads_and_iterates_the_episodes(
    sources: list[EpisodeSource], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import minari

    out = tmp_path / "out"
    merge(sources, out, "push-sim-test", description="a test campaign")
    want = expected(sources)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
    dataset = minari.load_dataset("push-sim-test-v0")
    assert dataset.total_episodes == 7
    # N observations and N - 1 transitions per episode (minari_export.py)
    assert dataset.total_steps == 7 * (STEPS - 1)
    starts = np.concatenate([[0], want["episode_ends"][:-1] + 1])
    for episode, start in zip(dataset.iterate_episodes(), starts, strict=True):
        rows = slice(int(start), int(start) + STEPS)
        np.testing.assert_array_equal(episode.observations, want["observations"][rows])
        np.testing.assert_array_equal(episode.actions, want["actions"][rows][:-1])
        np.testing.assert_allclose(episode.rewards, want["rewards"][rows][:-1])
        assert episode.truncations[-1] and not episode.truncations[:-1].any()
        assert not episode.terminations.any()


def test_the_card_has_the_papers_row_per_robot_success_and_provenance(
    sources: list[EpisodeSource], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    merge(sources, out, "push-sim-test", minari=False)
    want = expected(sources)
    card = json.loads((out / "card" / "stats.json").read_text())
    successes, transients, returns = [], [], []
    for source in sources:
        log = read_episodes(source.path)
        for i in range(log.n_episodes):
            if log.end[i] is EpisodeEnd.COMPLETED:
                achieved = log.achieved[log.steps_of(i)]
                successes.append(bool(achieved[-1]))
                transients.append(bool(achieved.any()))
                returns.append(float(log.rewards[log.steps_of(i)].astype(np.float64).sum()))
    assert card["n_episodes"] == 7 and card["n_transitions"] == 7 * STEPS
    assert card["duration_h"] == pytest.approx(7 * STEPS * 0.02 / 3600)
    assert card["success_rate"] == pytest.approx(np.mean(successes))
    assert card["transient_success_rate"] == pytest.approx(np.mean(transients))
    assert card["mean_return"] == pytest.approx(np.mean(returns))
    assert card["left_out"] == {"policy_error": 1}
    per_robot = card["success_rate_per_robot"]
    assert {robot: v["n_episodes"] for robot, v in per_robot.items()} == {
        "sim-0": 3,
        "sim-1": 2,
        "sim-2": 2,
    }
    # the test's episodes are short: the check says so
    assert card["episode_length"] == {"expected": 750, "found": [STEPS], "ok": False}
    assert [e["job_id"] for e in card["episodes"]] == list(want["job_id"])
    assert card["episodes"][0]["commit"] == sources[0].commit
    readme = (out / "card" / "README.md").read_text()
    assert f"| 7 | {7 * STEPS} |" in readme and "transient success rate" in readme
    for figure in ("success_per_robot.png", "cube_distance_after_reset.png"):
        assert (out / "card" / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- camera images, policy actions, self-test flags and metadata ---------------------------

LIFT_OBS_SIZE = 139
IMAGE_STEPS = 8
#: a new camera frame every STEPS_PER_FRAME policy steps, as the cameras run slower
STEPS_PER_FRAME = 3
METADATA = {
    "campaign": "lift-test",
    "repository": "https://example.org/policy.git",
    "action_noise": {"std": 0.04, "period": 4},
    "record_images": True,
}


def smooth_frame(rng: np.random.Generator) -> np.ndarray:
    """(3, 270, 270, 3) uint8: random smooth gradients (cheap to encode, like a scene)."""
    y, x = np.mgrid[0:270, 0:270] / 270.0
    weights = rng.uniform(-1, 1, size=(3, 1, 1, 3, 3))
    base = rng.uniform(60, 190, size=(3, 1, 1, 3))
    planes = np.stack([x, y, x * y], axis=-1)[None, :, :, None, :]
    return np.clip(base + 60 * (planes * weights).sum(-1), 0, 255).astype(np.uint8)


def image_record(index: int, rng: np.random.Generator, end: EpisodeEnd) -> EpisodeRecord:
    n = IMAGE_STEPS if end is EpisodeEnd.COMPLETED else IMAGE_STEPS // 2
    r = record(index, rng, end)
    r.observations = rng.uniform(-0.05, 0.05, size=(n, LIFT_OBS_SIZE)).astype(np.float32)
    for name in ("actions", "rewards", "achieved", "t_obs", "t_action"):
        setattr(r, name, getattr(r, name)[:n])
    r.policy_latency_s, r.late_ticks = r.policy_latency_s[:n], r.late_ticks[:n]
    r.policy_actions = r.actions - rng.normal(0, 0.04, size=r.actions.shape)
    n_frames = -(-n // STEPS_PER_FRAME)
    images = [image for _ in range(n_frames) for image in ci.encode_frame(smooth_frame(rng))]
    frame_of_step = np.arange(n) // STEPS_PER_FRAME
    r.camera_images = CameraRecording(images, frame_of_step * ci.N_CAMERAS)
    return r


def image_job_log(path: Path, seed: int, ends: list[EpisodeEnd]) -> Path:
    rng = np.random.default_rng(seed)
    with EpisodeLogWriter(path, LIFT, robot_id=1, obs_size=LIFT_OBS_SIZE) as writer:
        for index, end in enumerate(ends):
            writer.write_episode(image_record(index, rng, end))
    return path


@pytest.fixture(scope="module")
def image_sources(tmp_path_factory: pytest.TempPathFactory) -> list[EpisodeSource]:
    """Job logs with images, made once (the tests only read them)."""
    tmp_path = tmp_path_factory.mktemp("image-logs")
    completed = EpisodeEnd.COMPLETED
    plans = [[completed, completed], [EpisodeEnd.ROBOT_ERROR, completed], [completed]]
    return [
        EpisodeSource(
            image_job_log(tmp_path / f"lift{j}.hdf5", 10 + j, ends),
            job_id=200 + j,
            robot=f"sim-{j}",
            commit=f"{j:040x}",
            self_test_passed=j != 2,
        )
        for j, ends in enumerate(plans)
    ]


def expected_images(sources: list[EpisodeSource]) -> dict[str, Any]:
    """Per merged step the decoded frame its observation showed, every merged image (in
    order) and the merged index, from the job logs."""
    frames, images, index, policy_actions = [], [], [], []
    for source in sources:
        log = read_episodes(source.path)
        assert log.images is not None and log.obs_to_image_index is not None
        for i in range(log.n_episodes):
            if log.end[i] is not EpisodeEnd.COMPLETED:
                continue
            own = log.images_of(i)
            for j in log.obs_to_image_index[log.steps_of(i)]:
                frames.append(np.stack([ci.decode_image(im) for im in log.images[j : j + 3]]))
                index.append(len(images) + j - own.start)
            images += log.images[own]
            assert log.policy_actions is not None
            policy_actions.append(log.policy_actions[log.steps_of(i)])
    return {
        "frames": np.stack(frames),
        "images": images,
        "index": np.asarray(index, np.int64),
        "policy_actions": np.concatenate(policy_actions),
    }


def lift_image_env(tmp_path: Path) -> Any:
    return gym.make(
        "trifinger-cube-lift-sim-expert-image-v0",
        disable_env_checker=True,
        data_dir=tmp_path / "d",
    ).unwrapped


@pytest.fixture
def merged_images(
    image_sources: list[EpisodeSource], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> tuple[Path, dict[str, Any]]:
    """The image sources merged (the zarr store's path) and what the store must hold."""
    # image chunks that split frames and episodes
    monkeypatch.setattr(merge_module, "IMAGE_CHUNK_ROWS", 5)
    out = tmp_path / "out"
    stats = merge(image_sources, out, "lift-images", minari=False, metadata=METADATA)
    assert (stats.n_episodes, stats.left_out) == (4, {"robot_error": 1})
    want = expected_images(image_sources)
    # the dropped episode's images are not copied
    assert len(want["images"]) == 4 * 3 * ci.N_CAMERAS
    return out / "lift-images.zarr", want


# needs py-lmdb < 2 (pyproject.toml): the loader's get_dataset opens the store again in
# get_image_data while it has it open, which py-lmdb 2 refuses
def test_the_reference_loaders_get_dataset_gives_every_step_its_frame(
    merged_images: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    zarr_path, want = merged_images
    env = lift_image_env(tmp_path)
    dataset = env.get_dataset(zarr_path=zarr_path, clip=False)
    assert dataset["images"].shape == (4 * IMAGE_STEPS, 3, 3, 270, 270)
    assert dataset["images"].dtype == np.uint8
    np.testing.assert_array_equal(dataset["images"], want["frames"])
    part = env.get_dataset(zarr_path=zarr_path, clip=False, rng=(5, 20))
    np.testing.assert_array_equal(part["images"], want["frames"][5:20])
    some = np.array([0, 7, 8, 30])
    picked = env.get_dataset(zarr_path=zarr_path, clip=False, indices=some)
    np.testing.assert_array_equal(picked["images"], want["frames"][some])


def test_the_reference_loader_reads_the_merged_images(
    merged_images: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    zarr_path, want = merged_images
    env = lift_image_env(tmp_path)
    n_images = len(want["images"])
    image_stats = env.get_image_stats(zarr_path=zarr_path)
    assert image_stats == {
        "n_images": n_images,
        "n_cameras": 3,
        "n_channels": 3,
        "image_shape": (270, 270),
        "reorder_pixels": True,
    }
    all_images = env.get_image_data(rng=(0, n_images), zarr_path=zarr_path, n_threads=2)
    decoded = np.stack([ci.decode_image(image) for image in want["images"]])
    np.testing.assert_array_equal(all_images, decoded.reshape(-1, 3, 3, 270, 270))
    n_steps = 4 * IMAGE_STEPS
    index = env.convert_timestep_to_image_index(np.arange(n_steps), zarr_path=zarr_path)
    np.testing.assert_array_equal(index, want["index"])
    assert index.dtype == np.int64
    # every step's frame, as get_dataset puts them together from these two
    frames = all_images[index // ci.N_CAMERAS]
    np.testing.assert_array_equal(frames, want["frames"])

    store = zarr.LMDBStore(str(zarr_path), readonly=True)
    try:
        root = zarr.open(store=store, mode="r")
        assert root.attrs["metadata"] == METADATA
        assert dict(root["images"].attrs) == ci.image_attrs()
        # exactly the loader's arrays: the policy actions are in the D4RL file only
        assert sorted(root.keys()) == [
            "actions", "episode_ends", "images", "obs_to_image_index", "observations",
            "rewards", "timeouts",
        ]  # fmt: skip
    finally:
        store.close()

    with h5py.File(zarr_path.with_suffix(".hdf5")) as d4rl:
        assert [bytes(image) for image in d4rl["images"][:]] == want["images"]
        np.testing.assert_array_equal(d4rl["obs_to_image_index"][:], want["index"])
        assert {key: d4rl["images"].attrs[key] for key in ("n_cameras", "compression")} == {
            "n_cameras": 3,
            "compression": "image",
        }
        np.testing.assert_array_equal(d4rl["policy_actions"][:], want["policy_actions"])
        np.testing.assert_array_equal(
            d4rl["episodes/self_test_passed"][:], [True, True, True, False]
        )
        assert d4rl.attrs["campaign"] == "lift-test" and d4rl.attrs["record_images"]
        assert json.loads(d4rl.attrs["action_noise"]) == METADATA["action_noise"]


def test_sources_with_and_without_images_are_refused(
    image_sources: list[EpisodeSource], sources: list[EpisodeSource], tmp_path: Path
) -> None:
    plain = EpisodeSource(
        job_log(tmp_path / "plain.hdf5", 0, [EpisodeEnd.COMPLETED]),
        job_id=7,
        robot="sim-7",
        commit="7" * 40,
    )
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="job 7 episode 0 has no camera images"):
        merge([image_sources[0], plain], out, "mixed", minari=False)
    with pytest.raises(ValueError, match="job 200 episode 0 has camera images"):
        merge([plain, image_sources[0]], out, "mixed", minari=False)
    assert list(out.iterdir()) == []


def test_the_card_shows_a_users_html_as_text(
    image_sources: list[EpisodeSource], tmp_path: Path
) -> None:
    """A git ref is the user's text; git allows ``<``, ``>`` and ``=`` in it."""
    ref = "<img/src=x/onerror=alert(document.domain)>"
    metadata = {**METADATA, "ref": ref, "label": "a | b\n# heading"}
    merge(image_sources, tmp_path / "out", "lift-html", minari=False, metadata=metadata)
    readme = (tmp_path / "out" / "card" / "README.md").read_text()
    assert "<img" not in readme
    assert "| ref | &lt;img/src=x/onerror=alert(document.domain)&gt; |" in readme
    assert "| label | a \\| b # heading |" in readme


def test_the_card_and_minari_carry_the_metadata_and_self_tests(
    image_sources: list[EpisodeSource], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import minari

    out = tmp_path / "out"
    merge(image_sources, out, "lift-card", description="lift", metadata=METADATA)
    card = json.loads((out / "card" / "stats.json").read_text())
    assert card["metadata"] == METADATA
    assert card["n_images"] == 4 * 3 * ci.N_CAMERAS
    assert card["n_episodes_self_test_failed"] == 1
    assert [e["self_test_passed"] for e in card["episodes"]] == [True, True, True, False]
    readme = (out / "card" / "README.md").read_text()
    assert "| campaign | lift-test |" in readme
    assert '| action_noise | {"std": 0.04, "period": 4} |' in readme
    assert f"| 202 | sim-2 | `{image_sources[2].commit}` | 1 | FAILED |" in readme
    assert f"| 200 | sim-0 | `{image_sources[0].commit}` | 2 | passed |" in readme
    assert "![first camera frame](camera_frame.png)" in readme
    assert (out / "card" / "camera_frame.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
    dataset = minari.load_dataset("lift-card-v0")
    assert dataset.total_episodes == 4
    description = dataset.storage.metadata["description"]
    assert description.startswith("lift") and '"campaign": "lift-test"' in description
