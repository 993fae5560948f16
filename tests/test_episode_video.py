"""Episode videos rendered from a job's log (``worker/episode_video.py``).

A real short Push job of the bundled scripted policy on the simulator (fast clock) writes
the log; its video is rendered and decoded with PyAV: the frame count, the frame size,
H.264, and that the picture follows the logged state. A second log, written by the
log's own writer from that episode, adds what a short push never has: steps at which
the goal was reached (the success marker must be lit exactly on their frames), a failed
episode that got a few steps (it gets a video) and an empty one (it gets none).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import av
import numpy as np
import pytest
from policies import run_scripted_push

from trifinger_cluster.datasets.episode_log import EpisodeLogWriter, read_episodes
from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord
from trifinger_cluster.policy_interface.spaces import ObservationCodec
from trifinger_cluster.policy_interface.tasks import LIFT, N_JOINTS, PUSH, TICKS_PER_SECOND, Task
from trifinger_cluster.worker.episode_video import (
    HEADER_HEIGHT,
    SUCCESS_COLOUR,
    episode_states,
    frame_size,
    frame_steps,
    render_episode_videos,
    success_marker_box,
    video_name,
)
from trifinger_cluster.worker.goals import goal_for

STEPS = 100
FPS = 10
#: a failed episode of the synthetic log: this many steps, all in one state
FAILED_STEPS = 7
#: steps of the synthetic log's first episode at which the goal is reached
ACHIEVED_STEPS = (12, 13, 14, 61)
#: a value no observation holds, to find a field in the flat layout
TAG = 1234.5


@dataclasses.dataclass(frozen=True)
class Video:
    codec: str
    pixel_format: str
    width: int
    height: int
    frames: list[np.ndarray]


def decode(path: Path) -> Video:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        return Video(
            codec=stream.codec_context.name,
            pixel_format=str(stream.codec_context.pix_fmt),
            width=stream.codec_context.width,
            height=stream.codec_context.height,
            frames=frames,
        )


def marker_lit(frame: np.ndarray) -> bool:
    """Whether most of the success marker's box has its colour (H.264 blurs it a bit)."""
    x0, y0, x1, y1 = success_marker_box(frame.shape[1])
    box = frame[y0:y1, x0:x1].astype(np.int16)
    close = np.all(np.abs(box - np.array(SUCCESS_COLOUR)) < 40, axis=-1)
    return bool(close.mean() > 0.5)


def cameras(frame: np.ndarray) -> np.ndarray:
    return frame[HEADER_HEIGHT:].astype(np.float64)


@pytest.fixture(scope="module")
def real_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_scripted_push(tmp_path_factory.mktemp("job") / "out", 1, STEPS, robot_id=3)


@pytest.fixture(scope="module")
def real_videos(real_log: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return render_episode_videos(real_log, tmp_path_factory.mktemp("videos"), fps=FPS)


def test_frame_j_shows_the_step_at_time_j_over_fps() -> None:
    assert frame_steps(STEPS, 10).tolist() == list(range(0, STEPS, 5))
    assert frame_steps(101, 10).tolist() == list(range(0, 101, 5))
    assert frame_steps(3, 10).tolist() == [0]
    assert frame_steps(0, 10).tolist() == []
    # 12.5 fps: every fourth step; 50 fps: every step; never more frames than steps
    assert frame_steps(10, 12.5).tolist() == [0, 4, 8]
    assert frame_steps(10, 50).tolist() == list(range(10))
    with pytest.raises(ValueError, match="fps"):
        frame_steps(10, 60)


def test_the_video_of_a_real_episode_is_h264_at_its_frame_count_and_size(
    real_log: Path, real_videos: list[Path]
) -> None:
    assert [p.name for p in real_videos] == [video_name(0)] == ["episode-000.mp4"]
    video = decode(real_videos[0])
    assert video.codec == "h264"
    assert video.pixel_format == "yuv420p"
    assert (video.width, video.height) == frame_size() == (810, HEADER_HEIGHT + 270)
    assert len(video.frames) == -(-STEPS // (50 // FPS)) == 20
    assert all(f.shape == (video.height, video.width, 3) for f in video.frames)
    with av.open(str(real_videos[0])) as container:
        stream = container.streams.video[0]
        assert stream.average_rate == FPS
        assert stream.duration is not None and stream.time_base is not None
        assert float(stream.duration * stream.time_base) == pytest.approx(STEPS / 50)
    assert not list(real_videos[0].parent.glob("*.partial"))


def test_frames_differ_when_the_fingers_move(real_log: Path, real_videos: list[Path]) -> None:
    log = read_episodes(real_log)
    states = episode_states(log, 0)
    steps = frame_steps(STEPS, FPS)
    moved = np.abs(states.joint_positions[steps[-1]] - states.joint_positions[steps[0]])
    assert moved.max() > 0.2, "the scripted push should have moved the fingers"
    frames = decode(real_videos[0]).frames
    early_late = np.abs(cameras(frames[0]) - cameras(frames[-1])).mean()
    # the codec alone changes a still picture by far less (see the failed episode below)
    assert early_late > 2.0, early_late
    # the header tells the step: the two headers differ too
    assert np.abs(frames[0][:HEADER_HEIGHT].astype(float) - frames[-1][:HEADER_HEIGHT]).max() > 100


def test_the_cube_drawn_at_a_step_was_captured_nearest_to_that_steps_time(
    real_log: Path,
) -> None:
    log = read_episodes(real_log)
    codec = ObservationCodec(PUSH)
    camera = [
        codec.unflatten(row.astype(np.float64))["camera_observation"] for row in log.observations
    ]
    captured = log.t_obs - np.array([c["delay"][0] for c in camera]) * TICKS_PER_SECOND
    # tag each row's tracked position with its row, to see which row a drawn cube is from
    tagged = log.observations.copy()
    (x_index,) = np.flatnonzero(codec.flatten(tag_object_x(codec, log.observations[0])) == TAG)
    tagged[:, x_index] = np.arange(STEPS)
    states = episode_states(dataclasses.replace(log, observations=tagged), 0, codec)
    source = states.cube_positions[:, 0].astype(np.int64)
    assert np.array_equal(source, states.cube_positions[:, 0])
    # the tracker delivers a pose every 100 ticks, 90 ticks late: the nearest capture is
    # within 50 ticks of every step but those of the last 190 ticks (~10 steps), whose
    # nearer captures were never delivered ...
    gap = np.abs(captured[source] - log.t_obs)
    assert gap[: STEPS - 10].max() <= 50, gap
    # ... and no row has a capture nearer to the step's time
    for k in range(STEPS):
        assert gap[k] <= np.abs(captured - log.t_obs[k]).min(), k
    # the observation's own pose would be ~90 ticks old
    assert np.abs(captured[STEPS // 2] - log.t_obs[STEPS // 2]) >= 80


def tag_object_x(codec: ObservationCodec, row: np.ndarray) -> dict[str, object]:
    """The observation of ``row`` with its tracked x position set to TAG."""
    observation = codec.unflatten(row.astype(np.float64))
    observation["camera_observation"]["object_position"][0] = TAG
    return observation


@pytest.mark.parametrize("task", [PUSH, LIFT], ids=lambda t: t.name.value)
def test_the_states_are_read_from_each_tasks_observation_layout(task: Task, tmp_path: Path) -> None:
    codec = ObservationCodec(task)
    codec.space.seed(7)
    observations = [codec.space.sample() for _ in range(6)]
    n = len(observations)
    for observation in observations:
        camera = observation["camera_observation"]
        camera["delay"][:] = 0.0  # every pose captured at its own step's time
        camera["object_orientation"] /= np.linalg.norm(camera["object_orientation"])
    record = EpisodeRecord(
        episode_index=4,
        robot_id=1,
        goal=goal_for(task, 1, 4),
        observations=np.array([codec.flatten(o) for o in observations], dtype=np.float32),
        actions=np.zeros((n, N_JOINTS)),
        rewards=np.linspace(0, 1, n),
        achieved=np.zeros(n, dtype=bool),
        t_obs=np.arange(n, dtype=np.int64) * 20,
        t_action=np.arange(n, dtype=np.int64) * 20 + task.obs_action_delay,
        policy_latency_s=np.zeros(n),
        late_ticks=np.zeros(n, dtype=np.int32),
    )
    path = tmp_path / "episodes.hdf5"
    with EpisodeLogWriter(path, task, robot_id=1, obs_size=codec.size) as writer:
        writer.write_episode(record)
    states = episode_states(read_episodes(path), 0)
    assert states.episode_index == 4 and states.n_steps == n

    def leaves(group: str, key: str) -> np.ndarray:
        return np.array([o[group][key] for o in observations], dtype=np.float32)

    assert np.array_equal(states.joint_positions, leaves("robot_observation", "position"))
    assert np.array_equal(states.cube_positions, leaves("camera_observation", "object_position"))
    assert np.allclose(states.cube_orientations, leaves("camera_observation", "object_orientation"))
    assert np.array_equal(states.goal_position, record.goal.position)
    assert np.array_equal(states.goal_orientation, record.goal.orientation)


def cut(record: EpisodeRecord, index: int, rows: np.ndarray) -> EpisodeRecord:
    """A failed episode of the given rows of ``record``."""
    arrays = {
        name: getattr(record, name)[rows]
        for name in (
            "observations",
            "actions",
            "rewards",
            "achieved",
            "t_obs",
            "t_action",
            "policy_latency_s",
            "late_ticks",
        )
    }
    return dataclasses.replace(
        record, episode_index=index, end=EpisodeEnd.POLICY_ERROR, message="test", **arrays
    )


def synthetic_log(real_log: Path, path: Path) -> Path:
    """The real episode with goal-reached steps, a failed episode of FAILED_STEPS steps
    in one state, and an empty failed episode, written by the log's own writer."""
    log = read_episodes(real_log)
    real = log.record(0)
    achieved = np.zeros(real.n_steps, dtype=bool)
    achieved[list(ACHIEVED_STEPS)] = True

    with EpisodeLogWriter(path, PUSH, robot_id=3, obs_size=log.observations.shape[1]) as writer:
        writer.write_episode(dataclasses.replace(real, achieved=achieved))
        writer.write_episode(cut(real, 1, np.full(FAILED_STEPS, STEPS // 2)))
        writer.write_episode(cut(real, 2, np.zeros(0, dtype=np.int64)))
    return path


def test_the_success_marker_is_lit_exactly_on_the_frames_of_goal_reached_steps(
    real_log: Path, real_videos: list[Path], tmp_path: Path
) -> None:
    real_achieved = read_episodes(real_log).achieved
    real_frames = decode(real_videos[0]).frames
    steps = frame_steps(STEPS, FPS)
    # the real short push: the marker is lit on a frame iff a step it stands for reached
    # the goal (a 2 s push rarely does: then no frame is lit)
    assert [marker_lit(f) for f in real_frames] == [
        bool(real_achieved[s : s + 5].any()) for s in steps
    ]

    calls: list[int] = []
    videos = render_episode_videos(
        synthetic_log(real_log, tmp_path / "log.hdf5"),
        tmp_path,
        FPS,
        before_frame=lambda: calls.append(1),
    )
    # once before each of the 20 + 2 frames, and once more at the end of each video
    assert len(calls) == 20 + 2 + 2
    # the failed episode with steps gets a video, the empty one none
    assert [p.name for p in videos] == ["episode-000.mp4", "episode-001.mp4"]
    frames = decode(videos[0]).frames
    lit = [j for j, f in enumerate(frames) if marker_lit(f)]
    # frame j stands for steps 5j .. 5j+4: steps 12-14 are frame 2's, 61 is frame 12's
    assert lit == [2, 12]

    failed = decode(videos[1]).frames
    assert len(failed) == -(-FAILED_STEPS // 5) == 2
    # one state throughout: the cameras show the same picture (up to the codec)
    still = np.abs(cameras(failed[0]) - cameras(failed[1])).mean()
    assert still < 0.5, still


def test_a_render_stopped_by_its_caller_leaves_the_videos_finished_before(
    real_log: Path, tmp_path: Path
) -> None:
    real = read_episodes(real_log).record(0)
    log = tmp_path / "log.hdf5"
    with EpisodeLogWriter(log, PUSH, robot_id=3, obs_size=real.observations.shape[1]) as writer:
        writer.write_episode(cut(real, 0, np.arange(10)))
        writer.write_episode(cut(real, 1, np.arange(10, 20)))
    calls: list[int] = []

    def stop_in_the_second_video() -> None:
        calls.append(1)
        if len(calls) == 2 + 1 + 2:  # before the second frame of the second video
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_episode_videos(log, tmp_path / "videos", FPS, before_frame=stop_in_the_second_video)
    # the second video had its first frame encoded: it is deleted, with its partial file
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["episode-000.mp4"]
    assert len(decode(tmp_path / "videos" / "episode-000.mp4").frames) == 2
