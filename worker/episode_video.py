"""Episode videos, rendered from a job's log (``episodes.hdf5``), never from the control loop.

Each logged state is rebuilt in a PyBullet world of the renderer's own (a DIRECT client
that is never a robot's): the fingers at the observation's joint positions, the cube at
its tracked pose. The world is posed, never simulated. The three TriFinger cameras (the
``camera60/180/300`` poses of ``trifinger_simulation.camera.TriFingerCameras``) render it
in software (PyBullet's TinyRenderer: no display, no GPU), side by side under a header::

    +--------------------------------------------------------------+
    | episode, step, time, reward, return              [SUCCESS]   |
    | goal position, cube-to-goal distance                         |
    +--------------------+--------------------+--------------------+
    |      camera60      |     camera180      |     camera300      |
    +--------------------+--------------------+--------------------+

Frame ``j`` shows the step at episode time ``j / fps`` (:func:`frame_steps`), so a video
of ``n`` steps has ``ceil(n * fps / 50)`` frames and lasts as long as the episode. A frame
stands for the steps until the next one: its success marker is lit when the goal was
reached at any of them, so a momentary success between two frames is never missed. Its
reward and return are those of the step it shows (``rewards[k]`` is the reward of the
observation after action ``k``, as the log defines it).

What the renderer takes from each observation (the flat layout unflattened by
``ObservationCodec``): ``robot_observation/position`` (joints) and
``camera_observation/object_position``, ``object_orientation`` and ``delay``. The
tracker reports the cube ~90 ms late and at 10 Hz, so the cube drawn at step ``k`` is
the tracked pose whose capture time (observation time minus ``delay``) is nearest to
step ``k``'s time: the cube moves when the fingers push it, not a few steps later.

The goal is drawn over the images, not put into the world: TinyRenderer ignores
transparency, and an opaque goal cube would hide the cube exactly when it reaches the
goal. The goal cube's corners are projected with each camera's own view and projection
matrices, filled translucent and outlined, so it shows through the fingers too.

Nothing here is global: no signal handler, no priority, no environment. The caller (a
worker, or a separate renderer process) decides when and how nicely this runs, and may
hold it between frames (``before_frame``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
import pybullet
from scipy.spatial.transform import Rotation
from trifinger_simulation import camera as sim_camera
from trifinger_simulation import collision_objects
from trifinger_simulation.sim_finger import SimFinger

from trifinger_cluster.datasets.camera_images import CAMERA_NAMES
from trifinger_cluster.datasets.episode_log import EpisodesLog, read_episodes
from trifinger_cluster.policy_interface.protocol.job_options import video_name
from trifinger_cluster.policy_interface.spaces import ObservationCodec
from trifinger_cluster.policy_interface.tasks import (
    CUBE_WIDTH_M,
    STEP_SECONDS,
    TICKS_PER_SECOND,
    get_task,
)

from .video_encode import Mp4Writer

#: policy steps per second of episode (50)
STEPS_PER_SECOND = round(1 / STEP_SECONDS)
DEFAULT_FPS = 10.0
#: width and height of one camera's tile in pixels (the cameras' own 270 x 270)
TILE_SIZE = 270
HEADER_HEIGHT = 48
FINGER_TYPE = "trifingerpro"

# colours are RGB
_HEADER_BACKGROUND = (24, 24, 28)
_TEXT_COLOUR = (235, 235, 235)
_LABEL_COLOUR = (255, 255, 255)
#: the success marker's fill, also what tests look for in a decoded frame
SUCCESS_COLOUR = (40, 200, 60)
_GOAL_COLOUR = (255, 200, 0)
_GOAL_FILL_ALPHA = 0.35
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SUCCESS_TEXT = "SUCCESS"
_SUCCESS_BOX_WIDTH = 110


def _fps_fraction(fps: float) -> Fraction:
    rate = Fraction(fps).limit_denominator(1000)
    if not 0 < rate <= STEPS_PER_SECOND:
        raise ValueError(f"fps must be in (0, {STEPS_PER_SECOND}], not {fps}")
    return rate


def frame_steps(n_steps: int, fps: float) -> np.ndarray:
    """The step each frame shows: frame ``j`` shows the step at episode time ``j / fps``;
    ``ceil(n_steps * fps / 50)`` frames (exact rational arithmetic, no float drift)."""
    rate = _fps_fraction(fps)
    n_frames = -(-n_steps * rate.numerator // (rate.denominator * STEPS_PER_SECOND))
    frames = np.arange(n_frames, dtype=np.int64)
    return np.asarray((frames * STEPS_PER_SECOND * rate.denominator) // rate.numerator)


def success_marker_box(frame_width: int) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of the success marker in a frame ``frame_width`` wide."""
    return (frame_width - _SUCCESS_BOX_WIDTH - 8, 8, frame_width - 8, HEADER_HEIGHT - 8)


def frame_size(tile_size: int = TILE_SIZE) -> tuple[int, int]:
    """``(width, height)`` of a frame with tiles of ``tile_size`` pixels."""
    return len(CAMERA_NAMES) * tile_size, HEADER_HEIGHT + tile_size


# -- the states of an episode -----------------------------------------------------------
@dataclass(frozen=True)
class EpisodeStates:
    """What the video of one episode shows, one row per step of the episode."""

    episode_index: int
    joint_positions: np.ndarray  # (n, 9)
    #: the tracked cube pose captured nearest to each step's time (see the module doc)
    cube_positions: np.ndarray  # (n, 3)
    cube_orientations: np.ndarray  # (n, 4), quaternion x, y, z, w
    rewards: np.ndarray  # (n,)
    achieved: np.ndarray  # (n,) bool
    goal_position: np.ndarray  # (3,)
    goal_orientation: np.ndarray  # (4,)

    @property
    def n_steps(self) -> int:
        return len(self.rewards)


def _flat_indices(codec: ObservationCodec) -> dict[str, np.ndarray]:
    """Where each field the renderer needs sits in the flat observation: unflattening
    the positions 0, 1, 2, ... gives every leaf its own indices."""
    where: dict[str, Any] = codec.unflatten(np.arange(codec.size, dtype=np.float64))
    robot, camera = where["robot_observation"], where["camera_observation"]
    fields = {
        "joints": robot["position"],
        "cube_position": camera["object_position"],
        "cube_orientation": camera["object_orientation"],
        "delay": camera["delay"],
    }
    return {name: np.asarray(value).astype(np.int64).ravel() for name, value in fields.items()}


def _nearest_capture(t_obs: np.ndarray, captured: np.ndarray) -> np.ndarray:
    """For each step, the step whose tracked pose was captured nearest to its time."""
    # a tracker frame is never older than the one before it; the running maximum keeps
    # the search sorted if float rounding of the delay ever said otherwise
    captured = np.maximum.accumulate(captured)
    after = np.clip(np.searchsorted(captured, t_obs, side="left"), 0, len(captured) - 1)
    before = np.clip(after - 1, 0, len(captured) - 1)
    before_is_nearer = np.abs(captured[before] - t_obs) <= np.abs(captured[after] - t_obs)
    return np.where(before_is_nearer, before, after)


def episode_states(
    log: EpisodesLog, i: int, codec: ObservationCodec | None = None
) -> EpisodeStates:
    """The states of episode ``i`` (its position in the log) as the video shows them."""
    if codec is None:
        codec = ObservationCodec(get_task(str(log.attrs["task"])))
    if log.observations.shape[1] != codec.size:
        raise ValueError(
            f"the log's observations have {log.observations.shape[1]} values, the "
            f"{codec.task.name.value} layout {codec.size}"
        )
    rows = log.steps_of(i)
    observations = log.observations[rows].astype(np.float64)
    index = _flat_indices(codec)
    t_obs = log.t_obs[rows].astype(np.float64)
    captured = t_obs - observations[:, index["delay"][0]] * TICKS_PER_SECOND
    source = _nearest_capture(t_obs, captured) if len(t_obs) else np.zeros(0, np.int64)
    return EpisodeStates(
        episode_index=int(log.episode_index[i]),
        joint_positions=observations[:, index["joints"]],
        cube_positions=observations[source][:, index["cube_position"]],
        cube_orientations=observations[source][:, index["cube_orientation"]],
        rewards=log.rewards[rows].astype(np.float64),
        achieved=log.achieved[rows].astype(bool),
        goal_position=np.asarray(log.goal_position[i], dtype=np.float64),
        goal_orientation=np.asarray(log.goal_orientation[i], dtype=np.float64),
    )


# -- the scene ----------------------------------------------------------------------------
class ArenaScene:
    """A TriFingerPro, its arena and the cube in a PyBullet world of its own (DIRECT);
    posed state by state, never stepped. Use as a context manager, or call close()."""

    def __init__(self, tile_size: int = TILE_SIZE) -> None:
        if tile_size <= 0 or tile_size % 2:
            raise ValueError(f"tile_size must be positive and even (yuv420p), not {tile_size}")
        self.tile_size = tile_size
        # SimFinger connects a new DIRECT client of its own and builds the arena in it
        self._finger: Any = SimFinger(finger_type=FINGER_TYPE)
        self._client: int = self._finger._pybullet_client_id
        try:
            self._cube: Any = collision_objects.ColoredCubeV2(pybullet_client_id=self._client)
            cameras = sim_camera.TriFingerCameras(  # type: ignore[no-untyped-call]
                image_size=(tile_size, tile_size), pybullet_client_id=self._client
            )
        except BaseException:
            self.close()
            raise
        self._cameras: list[Any] = list(cameras.cameras)
        # world -> clip space of each camera; PyBullet's matrices are column-major lists
        self._world_to_clip = [
            np.asarray(c._proj_matrix).reshape(4, 4).T @ np.asarray(c._view_matrix).reshape(4, 4).T
            for c in self._cameras
        ]

    def pose(
        self, joints: np.ndarray, cube_position: np.ndarray, cube_orientation: np.ndarray
    ) -> None:
        self._finger.reset_finger_positions_and_velocities(list(map(float, joints)))
        self._cube.set_state(list(map(float, cube_position)), _unit_quaternion(cube_orientation))

    def render(self) -> list[np.ndarray]:
        """One (tile, tile, 3) uint8 RGB image per camera, in CAMERA_NAMES order."""
        images = []
        for camera in self._cameras:
            _, _, rgba, _, _ = pybullet.getCameraImage(
                self.tile_size,
                self.tile_size,
                viewMatrix=camera._view_matrix,
                projectionMatrix=camera._proj_matrix,
                renderer=pybullet.ER_TINY_RENDERER,
                flags=pybullet.ER_NO_SEGMENTATION_MASK,
                physicsClientId=self._client,
            )
            rgba = np.asarray(rgba, dtype=np.uint8).reshape(self.tile_size, self.tile_size, 4)
            images.append(np.ascontiguousarray(rgba[:, :, :3]))
        return images

    def project(self, camera: int, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (x right, y down) of world points ``(n, 3)`` in a camera."""
        homogeneous = np.hstack([points, np.ones((len(points), 1))])
        clip = homogeneous @ self._world_to_clip[camera].T
        ndc = clip[:, :2] / clip[:, 3:4]
        return np.column_stack(
            [(ndc[:, 0] + 1) / 2 * self.tile_size, (1 - ndc[:, 1]) / 2 * self.tile_size]
        )

    def close(self) -> None:
        if self._client < 0:
            return
        pybullet.disconnect(physicsClientId=self._client)
        self._client = -1
        # PyBullet reuses client ids: without this, the finger's and the objects' __del__
        # would later disconnect or empty whichever world got the id next (a robot's).
        self._finger._pybullet_client_id = -1
        for body in (getattr(self, "_cube", None), getattr(self._finger, "_table_id", None)):
            if body is not None:
                body._pybullet_client_id = -1

    def __enter__(self) -> ArenaScene:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _unit_quaternion(q: np.ndarray) -> list[float]:
    norm = float(np.linalg.norm(q))
    # a log row of zeros (no tracking yet) is drawn upright rather than failing
    return [0.0, 0.0, 0.0, 1.0] if norm < 1e-6 else [float(x) / norm for x in q]


# -- the overlay --------------------------------------------------------------------------
_CUBE_CORNERS = (
    np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    * CUBE_WIDTH_M
)
#: pairs of corners (indices above) that differ in one coordinate: the 12 edges
_CUBE_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def goal_corners(position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """The 8 corners of the goal cube in the world."""
    rotation = Rotation.from_quat(_unit_quaternion(orientation))
    return np.asarray(rotation.apply(_CUBE_CORNERS) + np.asarray(position))


def _draw_goal(tile: np.ndarray, corners_px: np.ndarray) -> None:
    points = np.round(corners_px).astype(np.int32)
    hull = cv2.convexHull(points)
    filled = tile.copy()
    cv2.fillConvexPoly(filled, hull, _GOAL_COLOUR, lineType=cv2.LINE_AA)
    cv2.addWeighted(filled, _GOAL_FILL_ALPHA, tile, 1 - _GOAL_FILL_ALPHA, 0, dst=tile)
    for a, b in _CUBE_EDGES:
        cv2.line(tile, tuple(points[a]), tuple(points[b]), _GOAL_COLOUR, 1, cv2.LINE_AA)


def _header(width: int, lines: Sequence[str], success: bool) -> np.ndarray:
    header = np.empty((HEADER_HEIGHT, width, 3), dtype=np.uint8)
    header[:] = _HEADER_BACKGROUND
    for row, text in enumerate(lines):
        cv2.putText(header, text, (8, 19 + 20 * row), _FONT, 0.45, _TEXT_COLOUR, 1, cv2.LINE_AA)
    if success:
        x0, y0, x1, y1 = success_marker_box(width)
        cv2.rectangle(header, (x0, y0), (x1, y1), SUCCESS_COLOUR, thickness=-1)
        cv2.putText(
            header, _SUCCESS_TEXT, (x0 + 14, y1 - 10), _FONT, 0.55, (0, 0, 0), 2, cv2.LINE_AA
        )
    return header


def _frame(
    scene: ArenaScene, states: EpisodeStates, step: int, next_step: int, returns: np.ndarray
) -> np.ndarray:
    scene.pose(
        states.joint_positions[step], states.cube_positions[step], states.cube_orientations[step]
    )
    corners = goal_corners(states.goal_position, states.goal_orientation)
    tiles = scene.render()
    for camera, (tile, name) in enumerate(zip(tiles, CAMERA_NAMES, strict=True)):
        _draw_goal(tile, scene.project(camera, corners))
        cv2.putText(tile, name, (6, scene.tile_size - 8), _FONT, 0.4, _LABEL_COLOUR, 1, cv2.LINE_AA)
    goal_mm = states.goal_position * 1000
    distance_mm = 1000 * float(np.linalg.norm(states.cube_positions[step] - states.goal_position))
    lines = (
        f"episode {states.episode_index}   step {step} / {states.n_steps}   "
        f"t {step * STEP_SECONDS:5.2f} s   reward {states.rewards[step]:.3f}   "
        f"return {returns[step]:.1f}",
        f"goal x {goal_mm[0]:+.0f}  y {goal_mm[1]:+.0f}  z {goal_mm[2]:+.0f} mm   "
        f"cube to goal {distance_mm:.0f} mm",
    )
    success = bool(states.achieved[step:next_step].any())
    width = len(tiles) * scene.tile_size
    return np.vstack([_header(width, lines, success), np.hstack(tiles)])


def episode_frames(
    scene: ArenaScene, states: EpisodeStates, fps: float = DEFAULT_FPS
) -> Iterator[np.ndarray]:
    """The frames of an episode's video, one at a time (RGB, ``frame_size``)."""
    steps = frame_steps(states.n_steps, fps)
    returns = np.cumsum(states.rewards)
    for j, step in enumerate(steps):
        next_step = int(steps[j + 1]) if j + 1 < len(steps) else states.n_steps
        yield _frame(scene, states, int(step), next_step, returns)


# -- videos -------------------------------------------------------------------------------
#: called before each frame is rendered (see render_episode_videos)
BeforeFrame = Callable[[], None]


def render_episode(
    scene: ArenaScene,
    states: EpisodeStates,
    path: Path,
    fps: float = DEFAULT_FPS,
    before_frame: BeforeFrame | None = None,
) -> Path:
    """Render and encode one episode's video to ``path``; returns it."""
    if states.n_steps == 0:
        raise ValueError(f"episode {states.episode_index} has no steps to render")
    width, height = frame_size(scene.tile_size)
    frames = episode_frames(scene, states, fps)
    with Mp4Writer(path, width, height, float(_fps_fraction(fps))) as writer:
        while True:
            if before_frame is not None:
                before_frame()
            frame = next(frames, None)  # rendered only now, after before_frame
            if frame is None:
                break
            writer.write(frame)
    return path


def render_episode_videos(
    log_path: Path,
    out_dir: Path,
    fps: float = DEFAULT_FPS,
    tile_size: int = TILE_SIZE,
    before_frame: BeforeFrame | None = None,
) -> list[Path]:
    """Write ``episode-000.mp4``, ... into ``out_dir`` for every episode of the log that
    has steps (completed ones, and failed ones that got anywhere); returns their paths,
    in the log's order. An empty episode gets no video.

    ``before_frame`` is called before every frame is rendered (and once more at the end
    of each video): a caller may block in it, e.g. while a realtime episode runs on this
    host, or raise to stop; the video being written is then deleted, those finished
    before stay."""
    _fps_fraction(fps)
    log = read_episodes(Path(log_path), images=False)
    codec = ObservationCodec(get_task(str(log.attrs["task"])))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    with ArenaScene(tile_size) as scene:
        for i in range(log.n_episodes):
            if int(log.n_steps[i]) == 0:
                continue
            states = episode_states(log, i, codec)
            path = out_dir / video_name(states.episode_index)
            paths.append(render_episode(scene, states, path, fps, before_frame))
    return paths


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m trifinger_cluster.worker.episode_video LOG OUT_DIR [--fps 10]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("log", type=Path, help="a job's episodes.hdf5")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--fps", type=float, default=DEFAULT_FPS)
    parser.add_argument("--tile-size", type=int, default=TILE_SIZE)
    args = parser.parse_args(argv)
    for path in render_episode_videos(args.log, args.out_dir, args.fps, args.tile_size):
        print(path)


if __name__ == "__main__":
    main()
