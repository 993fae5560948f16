"""The HDF5 episode log: round trip, layout, compression, crash survival."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from trifinger_cluster.datasets import camera_images
from trifinger_cluster.datasets.episode_log import (
    FORMAT,
    LAYOUT_VERSION,
    EpisodeLogWriter,
    LogImages,
    read_episodes,
)
from trifinger_cluster.datasets.records import CameraRecording, EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.tasks import LIFT, PUSH

OBS_SIZE = 97


def make_record(
    index: int,
    n: int = 5,
    end: EpisodeEnd = EpisodeEnd.COMPLETED,
    robot_id: int = 3,
    seed: int = 0,
) -> EpisodeRecord:
    rng = np.random.default_rng(seed + index)
    t_obs = np.arange(n, dtype=np.int64) * 20 + 1000 * index
    late_ticks = rng.integers(0, 3, n).astype(np.int32)
    return EpisodeRecord(
        episode_index=index,
        robot_id=robot_id,
        goal=Goal(position=rng.normal(size=3), orientation=rng.normal(size=4)),
        observations=rng.normal(size=(n, OBS_SIZE)).astype(np.float32),
        actions=rng.uniform(-0.397, 0.397, size=(n, 9)),
        rewards=rng.uniform(0, 1, size=n),
        achieved=rng.uniform(size=n) > 0.5,
        t_obs=t_obs,
        t_action=t_obs + 10 + late_ticks,
        policy_latency_s=rng.uniform(0, 0.01, size=n),
        late_ticks=late_ticks,
        end=end,
        message="" if end is EpisodeEnd.COMPLETED else f"failed: {end.value} ünïcode",
        duration_s=15.25 + index,
        extra={"cube_drop": float(index)},
    )


def write(path: Path, records: list[EpisodeRecord], **attrs: str | int | float) -> None:
    with EpisodeLogWriter(path, PUSH, robot_id=3, obs_size=OBS_SIZE, file_attrs=attrs) as w:
        for r in records:
            w.write_episode(r)


def test_round_trip_exact(tmp_path: Path) -> None:
    records = [
        make_record(0, n=5),
        make_record(1, n=3, end=EpisodeEnd.POLICY_ERROR),
        make_record(2, n=0, end=EpisodeEnd.POLICY_DIED),
        make_record(3, n=4),
    ]
    path = tmp_path / "episodes.hdf5"
    write(path, records)
    log = read_episodes(path)

    assert log.n_episodes == 4
    n_total = sum(r.n_steps for r in records)
    assert log.observations.shape == (n_total, OBS_SIZE)
    assert log.observations.dtype == np.float32
    assert log.actions.dtype == np.float32
    assert log.rewards.dtype == np.float32
    assert log.timeouts.dtype == np.bool_
    assert log.episode_ends.dtype == np.int64
    assert not log.terminals.any()
    np.testing.assert_array_equal(log.episode_ends, [4, 7, 7, 11])

    for i, r in enumerate(records):
        s = log.steps_of(i)
        assert s.stop - s.start == r.n_steps
        np.testing.assert_array_equal(log.observations[s], r.observations)
        np.testing.assert_array_equal(log.actions[s], r.actions.astype(np.float32))
        np.testing.assert_array_equal(log.rewards[s], r.rewards.astype(np.float32))
        np.testing.assert_array_equal(log.achieved[s], r.achieved)
        np.testing.assert_array_equal(log.t_obs[s], r.t_obs)
        np.testing.assert_array_equal(log.t_action[s], r.t_action)
        np.testing.assert_array_equal(log.policy_latency_s[s], r.policy_latency_s)
        np.testing.assert_array_equal(log.late_ticks[s], r.late_ticks)
        np.testing.assert_array_equal(log.late[s], r.late)
        expected_timeouts = np.zeros(r.n_steps, dtype=bool)
        if r.end is EpisodeEnd.COMPLETED and r.n_steps:
            expected_timeouts[-1] = True
        np.testing.assert_array_equal(log.timeouts[s], expected_timeouts)
        assert log.episode_index[i] == r.episode_index
        assert log.robot_id[i] == r.robot_id
        np.testing.assert_array_equal(log.goal_position[i], r.goal.position)
        np.testing.assert_array_equal(log.goal_orientation[i], r.goal.orientation)
        assert log.n_steps[i] == r.n_steps
        assert log.end[i] is r.end
        assert log.message[i] == r.message
        assert log.duration_s[i] == r.duration_s
        assert log.extra[i] == r.extra

        back = log.record(i)
        assert back.end is r.end and back.n_steps == r.n_steps
        np.testing.assert_array_equal(back.observations, r.observations)


def test_timeouts_only_on_completed_episodes(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0, n=5, end=EpisodeEnd.POLICY_TIMEOUT), make_record(1, n=5)])
    log = read_episodes(path)
    np.testing.assert_array_equal(np.flatnonzero(log.timeouts), [9])
    np.testing.assert_array_equal(log.episode_ends, [4, 9])


def test_layout_attributes(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0)], job_id="job-42", seed=7, sim_dt=0.001)
    log = read_episodes(path)
    a = log.attrs
    assert a["layout_version"] == LAYOUT_VERSION == 2
    assert a["format"] == FORMAT == "trifinger-cluster episodes"
    assert a["task"] == "push"
    assert a["robot_id"] == 3
    assert a["episode_length"] == PUSH.episode_length
    assert a["obs_action_delay"] == PUSH.obs_action_delay
    assert a["ticks_per_step"] == 20
    assert "sorted" in a["observation_layout"]
    assert "trifinger_rl_datasets" in a["observation_layout"]
    for word in ("t_obs", "t_action", "late_ticks"):
        assert word in a["timing_doc"]
    assert a["job_id"] == "job-42" and a["seed"] == 7 and a["sim_dt"] == 0.001
    json.dumps(a)  # attributes come back as plain Python values

    with h5py.File(path, "r") as f:
        names: list[str] = []
        f.visititems(
            lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None
        )
        assert len(names) == 22
        for name in names:
            assert f[name].attrs["description"], name


def test_datasets_chunked_compressed_resizable(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0)])
    per_step = [
        "observations", "actions", "rewards", "timeouts", "terminals", "achieved",
        "timing/t_obs", "timing/t_action", "timing/policy_latency_s",
        "timing/late_ticks", "timing/late",
    ]  # fmt: skip
    with h5py.File(path, "r") as f:
        for name in per_step:
            ds = f[name]
            assert ds.chunks is not None, name
            assert ds.compression in ("gzip", "lzf"), name
            assert ds.maxshape[0] is None, name
            assert ds.shape[0] == 5, name
        assert f["episode_ends"].maxshape == (None,)
        assert f["episodes/end"].dtype == h5py.string_dtype("utf-8")


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0)])
    with pytest.raises(FileExistsError):
        EpisodeLogWriter(path, LIFT, robot_id=1, obs_size=OBS_SIZE)
    assert read_episodes(path).n_episodes == 1


def test_wrong_shapes_are_refused_and_file_stays_readable(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    with EpisodeLogWriter(path, PUSH, robot_id=3, obs_size=OBS_SIZE) as w:
        w.write_episode(make_record(0))
        bad = make_record(1)
        bad.actions = bad.actions[:, :8]
        with pytest.raises(ValueError, match="actions has shape"):
            w.write_episode(bad)
    assert read_episodes(path).n_episodes == 1


def test_file_attrs_cannot_shadow_layout(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="layout_version"):
        EpisodeLogWriter(
            tmp_path / "e.hdf5", PUSH, robot_id=3, obs_size=OBS_SIZE,
            file_attrs={"layout_version": 2},
        )  # fmt: skip


def test_empty_log_reads(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [])
    log = read_episodes(path)
    assert log.n_episodes == 0
    assert log.observations.shape == (0, OBS_SIZE)


def test_survives_sigkill_after_two_episodes(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    script = textwrap.dedent(
        f"""
        import os, signal, sys
        from pathlib import Path
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_hdf5_log import make_record, OBS_SIZE
        from trifinger_cluster.policy_interface.tasks import PUSH
        from trifinger_cluster.datasets.episode_log import EpisodeLogWriter
        from trifinger_cluster.datasets.records import EpisodeEnd

        w = EpisodeLogWriter(Path({str(path)!r}), PUSH, robot_id=3, obs_size=OBS_SIZE)
        w.write_episode(make_record(0, n=5))
        w.write_episode(make_record(1, n=4, end=EpisodeEnd.POLICY_ERROR))
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()

    log = read_episodes(path)
    assert log.n_episodes == 2
    np.testing.assert_array_equal(log.episode_ends, [4, 8])
    second = log.observations[log.steps_of(1)]
    np.testing.assert_array_equal(second, make_record(1, n=4).observations)
    assert log.end == [EpisodeEnd.COMPLETED, EpisodeEnd.POLICY_ERROR]


def test_reader_ignores_half_written_episode(tmp_path: Path) -> None:
    """Steps appended but the episode rows never written (killed inside write_episode)."""
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0, n=5)])
    with h5py.File(path, "a") as f:
        for name in ("observations", "rewards", "timing/t_obs"):
            ds = f[name]
            ds.resize(ds.shape[0] + 3, axis=0)
        ds = f["episodes/index"]
        ds.resize(2, axis=0)
    log = read_episodes(path)
    assert log.n_episodes == 1
    assert log.observations.shape[0] == log.rewards.shape[0] == log.t_obs.shape[0] == 5
    assert log.episode_index.shape == (1,)


def fake_recording(n: int, n_frames: int, seed: int) -> CameraRecording:
    """n steps showing n_frames frames in turn; the images are arbitrary bytes (the log
    stores them as given)."""
    rng = np.random.default_rng(seed)
    n_images = n_frames * camera_images.N_CAMERAS
    images = [rng.bytes(int(rng.integers(0, 50))) for _ in range(n_images)]
    frame = np.minimum(np.arange(n) // 2, n_frames - 1)
    return CameraRecording(images=images, obs_to_image=frame * camera_images.N_CAMERAS)


def with_extras(r: EpisodeRecord, n_frames: int, seed: int) -> EpisodeRecord:
    r.policy_actions = r.actions + np.random.default_rng(seed).normal(0, 0.1, r.actions.shape)
    r.camera_images = fake_recording(r.n_steps, n_frames, seed)
    return r


def test_policy_actions_and_camera_images_round_trip(tmp_path: Path) -> None:
    died_at_once = make_record(2, n=0, end=EpisodeEnd.POLICY_DIED)
    died_at_once.policy_actions = np.zeros((0, 9))
    died_at_once.camera_images = CameraRecording(images=[], obs_to_image=np.zeros(0, np.int64))
    records = [
        make_record(0, n=4),  # neither: the optional datasets appear with a later episode
        with_extras(make_record(1, n=6), n_frames=3, seed=1),
        died_at_once,
        with_extras(make_record(3, n=5), n_frames=3, seed=3),
    ]
    path = tmp_path / "episodes.hdf5"
    write(path, records)
    log = read_episodes(path)
    assert log.has_images and log.policy_actions is not None and log.images is not None
    assert log.policy_actions.dtype == np.float32 and log.obs_to_image_index.dtype == np.int64
    assert log.image_attrs == camera_images.image_attrs()
    assert len(log.images) == (3 + 3) * camera_images.N_CAMERAS
    # the first episode had neither: its actions stand in, and it points at no image
    np.testing.assert_array_equal(log.policy_actions[:4], log.actions[:4])
    np.testing.assert_array_equal(log.obs_to_image_index[:4], -1)
    assert log.record(0).camera_images is None
    offset = 0
    for i, r in enumerate(records[1:], start=1):
        back = log.record(i)
        assert r.policy_actions is not None and back.policy_actions is not None
        np.testing.assert_array_equal(back.policy_actions, r.policy_actions.astype(np.float32))
        assert r.camera_images is not None
        if not r.camera_images.images:
            assert back.camera_images is None
            continue
        assert back.camera_images is not None
        assert back.camera_images.images == r.camera_images.images
        np.testing.assert_array_equal(back.camera_images.obs_to_image, r.camera_images.obs_to_image)
        # the file's index is global: into all the log's images
        np.testing.assert_array_equal(
            log.obs_to_image_index[log.steps_of(i)], r.camera_images.obs_to_image + offset
        )
        offset += len(r.camera_images.images)

    lazy = read_episodes(path, images=False)
    assert lazy.images is None and lazy.has_images
    with LogImages(path) as images:
        assert images.read(lazy.images_of(3)) == records[3].camera_images.images  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="without its images"):
        lazy.record(1)


def test_a_log_without_extras_has_none(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0)])
    log = read_episodes(path)
    assert log.policy_actions is None and not log.has_images and log.images is None
    back = log.record(0)
    assert back.policy_actions is None and back.camera_images is None
    with h5py.File(path, "r") as f:
        assert "images" not in f and "policy_actions" not in f


def test_a_layout_1_log_still_reads(tmp_path: Path) -> None:
    path = tmp_path / "episodes.hdf5"
    write(path, [make_record(0, n=5)])
    with h5py.File(path, "a") as f:
        f.attrs["layout_version"] = 1
    log = read_episodes(path)
    assert log.n_episodes == 1 and log.attrs["layout_version"] == 1
    np.testing.assert_array_equal(log.observations, make_record(0, n=5).observations)
    with h5py.File(path, "a") as f:
        f.attrs["layout_version"] = 99
    with pytest.raises(ValueError, match="layout_version 99"):
        read_episodes(path)


@pytest.mark.parametrize(
    "spoil, message",
    [
        (lambda r: setattr(r, "policy_actions", r.actions[:, :8]), "policy_actions has shape"),
        (
            lambda r: setattr(r.camera_images, "obs_to_image", np.zeros(2, np.int64)),
            "obs_to_image has shape",
        ),
        (lambda r: r.camera_images.images.pop(), "not whole frames"),
        (lambda r: r.camera_images.obs_to_image.__iadd__(3), "points outside"),
        (lambda r: r.camera_images.obs_to_image.__setitem__(0, 1), "inside a frame"),
    ],
)
def test_bad_extras_are_refused(tmp_path: Path, spoil: Any, message: str) -> None:
    path = tmp_path / "episodes.hdf5"
    with EpisodeLogWriter(path, PUSH, robot_id=3, obs_size=OBS_SIZE) as w:
        bad = with_extras(make_record(0, n=6), n_frames=3, seed=0)
        spoil(bad)
        with pytest.raises(ValueError, match=message):
            w.write_episode(bad)
    assert read_episodes(path).n_episodes == 0


def test_images_of_equal_lengths_round_trip(tmp_path: Path) -> None:
    """h5py would take equally long images for a 2-D array: the writer avoids that."""
    r = make_record(0, n=2)
    same = [bytes([k]) * 7 for k in range(camera_images.N_CAMERAS)]
    r.camera_images = CameraRecording(images=same, obs_to_image=np.zeros(2, np.int64))
    path = tmp_path / "episodes.hdf5"
    write(path, [r])
    assert read_episodes(path).images == same
