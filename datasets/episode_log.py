"""The HDF5 episode log of a job (``episodes.hdf5``): its layout, writer and reader.

This module is the only place that knows the layout; anything else reads the file through
:func:`read_episodes` (and a log's camera images through :class:`LogImages`). It is longer
than most modules for that reason: the layout, its writer and its reader change together. Layout
version 2 (version 1 is the same without the optional datasets; the reader reads both)::

    /                        file attributes describe the layout (see LAYOUT_ATTRS below)
    observations   (N, obs)  float32   D4RL keys, one row per policy step of all episodes
    actions        (N, 9)    float32
    rewards        (N,)      float32
    timeouts       (N,)      bool      True on the last step of a COMPLETED episode only
    terminals      (N,)      bool      always False (D4RL convention: terminals not set)
    episode_ends   (E,)      int64     index of the last step of each episode
    achieved       (N,)      bool      goal reached at the observation after action k
    timing/t_obs             int64     tick at which observation k was taken
    timing/t_action          int64     first tick at which action k was applied
    timing/policy_latency_s  float64   wall time from observation sent to action back
    timing/late_ticks        int32     how late action k was applied, 0 when on time
    timing/late              bool      late_ticks > 0
    episodes/index           int64     per episode, E rows
    episodes/robot_id        int64
    episodes/goal_position   (E, 3) float64
    episodes/goal_orientation (E, 4) float64, quaternion x, y, z, w
    episodes/first_step      int64     row of the episode's first step
    episodes/n_steps         int64
    episodes/end             str       an EpisodeEnd value ("completed", "policy_error", ...)
    episodes/message         str
    episodes/duration_s      float64
    episodes/extra           str       JSON object of EpisodeRecord.extra

Optional, created when the first episode that has them is written:

    policy_actions (N, 9)    float32   the policy's actions before the worker's action noise
                                       (EpisodeRecord.policy_actions); present when the job
                                       had noise. Rows of an episode without them (none in
                                       practice: a job's noise is on or off) copy ``actions``.
    images         (M,)      vlen uint8  every encoded camera image of the job
                                       (``camera_images.py``): frame after frame, n_cameras
                                       images per frame in camera order; its attributes
                                       are ``camera_images.image_attrs()``
    obs_to_image_index (N,)  int64     index in ``images`` of the first camera's image of
                                       the frame observation k showed; -1 in an episode
                                       that recorded no images
    episodes/first_image     int64     index in ``images`` of the episode's first image
    episodes/n_images        int64     images the episode recorded (0: none)

Episodes that did not complete are written too (their ``episodes/end`` says why); they may
be shorter than the task's episode length and even empty. D4RL readers that split on
``timeouts`` should split on ``episode_ends`` instead, or keep only completed episodes: a
failed episode's last step has ``timeouts`` False. For an empty episode ``episode_ends``
repeats the previous episode's end (or is -1), so ``first_step`` and ``n_steps`` are the
unambiguous way to find an episode's rows (:meth:`EpisodesLog.steps_of`).

Crash safety: the writer builds the file in memory (an HDF5 file image in a
``BytesIO``) and, after every episode, replaces ``episodes.hdf5`` with the whole image
(write to a temporary file, fsync, rename). A writer killed at any point, or a disk that
fills up, leaves the last complete file: every episode finished before. HDF5 itself never
writes to the disk, because libhdf5 does not survive a failed write: a file whose flush
hit ENOSPC cannot be closed, and the process segfaults when it exits. The log of one job
is a few MB (an 8-episode Push job: ~3 MB), so the image is cheap to hold and rewrite.
Camera images change that: the simulator's cameras deliver 10 frames per second of
episode, each three encoded images of together ~50 kB (``camera_images.py``; a rendered
arena, noise would be twice that). A 30 s Lift episode adds ~15 MB to the image held in
memory, so a 6-episode job holds ~90 MB and rewrites ~300 MB in all (each episode
rewrites the file so far). Images are recorded on the fast clock only.
Within the file, per-episode datasets are grown last, ``episode_ends`` very last, and the
reader trusts only episodes that ``episode_ends`` lists.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from trifinger_cluster.policy_interface.tasks import (
    MAX_EPISODE_STEPS,
    N_JOINTS,
    TICKS_PER_STEP,
    Task,
)

from . import camera_images, hdf5_safety
from .records import CameraRecording, EpisodeEnd, EpisodeRecord, Goal

LAYOUT_VERSION = 2
#: layouts this reader reads; version 1 has none of the optional datasets
READABLE_LAYOUT_VERSIONS = (1, 2)
#: the log's file name in a job's folder and among its artifacts
EPISODE_LOG_FILE = "episodes.hdf5"
FORMAT = "trifinger-cluster episodes"

OBSERVATION_LAYOUT = (
    "observations[k] is the flat observation the policy was given at step k: the dict "
    "observation flattened as trifinger_rl_datasets flattens it (gymnasium.spaces.flatten, "
    "keys sorted alphabetically at every level, camera images excluded), stored as float32."
)
TIMING_DOC = (
    "Times are robot ticks (1 kHz time index t); row k is policy step k. "
    "t_obs[k]: tick at which observation k is taken (the policy sees it). "
    "t_action[k]: first tick at which action k is applied (t_obs[k] + obs_action_delay "
    "when on time, later when late). "
    "late_ticks[k]: how many ticks after its due tick action k was first applied; "
    "0 when on time. late[k]: late_ticks[k] > 0. "
    "policy_latency_s[k]: wall time from observation k sent to action k back. "
    "rewards[k] and achieved[k] belong to the observation after action k."
)

_STRING = h5py.string_dtype(encoding="utf-8")
# ~1 s of Push steps per chunk: big enough for gzip to pay off, small enough that a
# flush after each episode does not rewrite much.
_STEP_CHUNK_ROWS = 1024
_EPISODE_CHUNK_ROWS = 64
_COMPRESSION = "gzip"
_COMPRESSION_LEVEL = 4


@dataclass(frozen=True)
class _Column:
    name: str  # path inside the file
    dtype: Any
    inner: tuple[int, ...]  # shape of one row
    description: str


def _step_columns(obs_size: int) -> tuple[_Column, ...]:
    return (
        _Column("observations", np.float32, (obs_size,), "flat observation at step k, float32"),
        _Column("actions", np.float32, (N_JOINTS,), "joint torques in Nm, as applied"),
        _Column("rewards", np.float32, (), "reward of the observation after action k"),
        _Column(
            "timeouts",
            np.bool_,
            (),
            "True on the last step of a COMPLETED episode only (D4RL)",
        ),
        _Column("terminals", np.bool_, (), "always False: terminals are not set (D4RL)"),
        _Column("achieved", np.bool_, (), "goal reached at the observation after action k"),
        _Column("timing/t_obs", np.int64, (), "tick at which observation k is taken"),
        _Column("timing/t_action", np.int64, (), "first tick at which action k is applied"),
        _Column(
            "timing/policy_latency_s",
            np.float64,
            (),
            "wall time in s from observation k sent to action k back",
        ),
        _Column("timing/late_ticks", np.int32, (), "ticks action k was late, 0 when on time"),
        _Column("timing/late", np.bool_, (), "late_ticks > 0"),
    )


# Order matters: the reader trusts episode_ends, so it is grown last.
_EPISODE_COLUMNS = (
    _Column("episodes/index", np.int64, (), "episode index within the job"),
    _Column("episodes/robot_id", np.int64, (), "robot that ran the episode"),
    _Column("episodes/goal_position", np.float64, (3,), "goal position in m"),
    _Column(
        "episodes/goal_orientation",
        np.float64,
        (4,),
        "goal orientation, quaternion x, y, z, w",
    ),
    _Column("episodes/first_step", np.int64, (), "row of the episode's first step"),
    _Column("episodes/n_steps", np.int64, (), "steps run (short when the episode failed)"),
    _Column("episodes/end", _STRING, (), "why the episode stopped (EpisodeEnd value)"),
    _Column("episodes/message", _STRING, (), "human-readable detail of the end"),
    _Column("episodes/duration_s", np.float64, (), "wall-clock duration in s"),
    _Column("episodes/extra", _STRING, (), "JSON object of extra per-episode numbers"),
    _Column("episode_ends", np.int64, (), "index of the last step of each episode"),
)
_POLICY_ACTIONS = _Column(
    "policy_actions", np.float32, (N_JOINTS,), "the policy's actions before the action noise"
)
_OBS_TO_IMAGE = _Column(
    "obs_to_image_index",
    np.int64,
    (),
    "index in images of the first camera's image of the frame observation k showed; "
    "-1 when the episode recorded no images",
)
_FIRST_IMAGE = _Column("episodes/first_image", np.int64, (), "index of the first image")
_N_IMAGES = _Column("episodes/n_images", np.int64, (), "images the episode recorded")
_IMAGES = "images"
#: encoded images per HDF5 chunk of ``images``: one chunk is ~3 MB
_IMAGE_CHUNK_ROWS = 32


class EpisodeLogWriter:
    """Appends finished episodes to a new ``episodes.hdf5``; use as a context manager.

    The file must not exist yet: a job's log is written once, and silently replacing an
    earlier attempt's log would lose data.
    """

    def __init__(
        self,
        path: Path,
        task: Task,
        robot_id: int,
        obs_size: int,
        file_attrs: dict[str, str | int | float] | None = None,
    ) -> None:
        self.path = Path(path)
        self.task = task
        self.robot_id = int(robot_id)
        self.obs_size = int(obs_size)
        self._n_steps = 0
        self._n_episodes = 0
        if self.path.exists():
            raise FileExistsError(f"episode log {self.path} exists already")
        self._image = io.BytesIO()
        self._file: h5py.File | None = h5py.File(self._image, "w")
        try:
            self._write_layout(file_attrs or {})
            self._persist()
        except BaseException:
            self.close()
            raise

    def _persist(self) -> None:
        """Replace the file on disk with the current image; OSError (a full disk) leaves
        the previous complete file in place."""
        self._require_open().flush()
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with tmp.open("wb") as handle:
                handle.write(self._image.getbuffer())
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    def _write_layout(self, file_attrs: dict[str, str | int | float]) -> None:
        f = self._require_open()
        layout: dict[str, str | int | float] = {
            "layout_version": LAYOUT_VERSION,
            "format": FORMAT,
            "task": self.task.name.value,
            "robot_id": self.robot_id,
            "episode_length": self.task.episode_length,
            "obs_action_delay": self.task.obs_action_delay,
            "ticks_per_step": TICKS_PER_STEP,
            "obs_size": self.obs_size,
            "observation_layout": OBSERVATION_LAYOUT,
            "timing_doc": TIMING_DOC,
            "timeouts_doc": (
                "timeouts is True only on the last step of a COMPLETED episode; every "
                "episode, failed ones included, is listed in episode_ends and episodes/*"
            ),
        }
        clash = sorted(set(file_attrs) & set(layout))
        if clash:
            raise ValueError(f"file_attrs {clash} would overwrite layout attributes; rename them")
        for key, value in {**layout, **file_attrs}.items():
            f.attrs[key] = value
        f.create_group("timing").attrs["description"] = "per-step timing, row k = step k"
        f.create_group("episodes").attrs["description"] = "per-episode data, row i = episode i"
        for col in _step_columns(self.obs_size):
            self._create(col, _STEP_CHUNK_ROWS, compress=True)
        for col in _EPISODE_COLUMNS:
            # gzip on variable-length strings compresses only heap pointers: pointless.
            self._create(col, _EPISODE_CHUNK_ROWS, compress=col.dtype is not _STRING)

    def _create(self, col: _Column, chunk_rows: int, *, compress: bool) -> None:
        f = self._require_open()
        ds = f.create_dataset(
            col.name,
            shape=(0, *col.inner),
            maxshape=(None, *col.inner),
            chunks=(chunk_rows, *col.inner),
            dtype=col.dtype,
            compression=_COMPRESSION if compress else None,
            compression_opts=_COMPRESSION_LEVEL if compress else None,
        )
        ds.attrs["description"] = col.description

    def _require_open(self) -> h5py.File:
        if self._file is None:
            raise ValueError(f"episode log {self.path} is closed")
        return self._file

    @property
    def n_episodes(self) -> int:
        return self._n_episodes

    def write_episode(self, record: EpisodeRecord) -> None:
        """Append one finished episode and write the file to disk."""
        f = self._require_open()
        n = record.n_steps
        self._check_shapes(record, n)
        first = self._n_steps
        completed = record.end is EpisodeEnd.COMPLETED
        timeouts = np.zeros(n, dtype=np.bool_)
        if completed and n > 0:
            timeouts[-1] = True
        steps: dict[str, np.ndarray] = {
            "observations": record.observations,
            "actions": record.actions,
            "rewards": record.rewards,
            "timeouts": timeouts,
            "terminals": np.zeros(n, dtype=np.bool_),
            "achieved": record.achieved,
            "timing/t_obs": record.t_obs,
            "timing/t_action": record.t_action,
            "timing/policy_latency_s": record.policy_latency_s,
            "timing/late_ticks": record.late_ticks,
            "timing/late": record.late,
        }
        for name, values in steps.items():
            _append(f[name], values)
        optional = self._write_optional_steps(record, first)
        episode: dict[str, Any] = {
            "episodes/index": record.episode_index,
            "episodes/robot_id": record.robot_id,
            "episodes/goal_position": np.asarray(record.goal.position, dtype=np.float64),
            "episodes/goal_orientation": np.asarray(record.goal.orientation, dtype=np.float64),
            "episodes/first_step": first,
            "episodes/n_steps": n,
            "episodes/end": record.end.value,
            "episodes/message": record.message,
            "episodes/duration_s": record.duration_s,
            "episodes/extra": json.dumps({k: float(v) for k, v in record.extra.items()}),
            **optional,
            "episode_ends": first + n - 1,
        }
        # Insertion order above follows _EPISODE_COLUMNS: episode_ends is written last.
        for name, value in episode.items():
            _append_row(f[name], value)
        self._n_steps += n
        self._n_episodes += 1
        self._persist()

    def _write_optional_steps(self, record: EpisodeRecord, first: int) -> dict[str, int]:
        """Append the policy actions and camera images (creating their datasets the first
        time an episode has them); returns the optional per-episode values."""
        f = self._require_open()
        if record.policy_actions is not None and _POLICY_ACTIONS.name not in f:
            self._create(_POLICY_ACTIONS, _STEP_CHUNK_ROWS, compress=True)
            _append(f[_POLICY_ACTIONS.name], f["actions"][:first])
        if _POLICY_ACTIONS.name in f:
            own = record.policy_actions
            _append(f[_POLICY_ACTIONS.name], record.actions if own is None else own)
        recording = record.camera_images
        if recording is None and _IMAGES not in f:
            return {}
        if _IMAGES not in f:
            self._create_image_datasets(first)
        images = f[_IMAGES]
        first_image = int(images.shape[0])
        if recording is None:
            _append(f[_OBS_TO_IMAGE.name], np.full(record.n_steps, -1, dtype=np.int64))
            return {_FIRST_IMAGE.name: first_image, _N_IMAGES.name: 0}
        append_encoded(images, recording.images)
        index = np.asarray(recording.obs_to_image, dtype=np.int64) + first_image
        _append(f[_OBS_TO_IMAGE.name], index)
        return {_FIRST_IMAGE.name: first_image, _N_IMAGES.name: len(recording.images)}

    def _create_image_datasets(self, first_step: int) -> None:
        f = self._require_open()
        images = f.create_dataset(
            _IMAGES,
            shape=(0,),
            maxshape=(None,),
            chunks=(_IMAGE_CHUNK_ROWS,),
            dtype=h5py.vlen_dtype(np.dtype(np.uint8)),
        )
        images.attrs["description"] = (
            "encoded camera images (trifinger_cluster.datasets.camera_images), frame after "
            "frame, n_cameras images per frame in camera order"
        )
        for key, value in camera_images.image_attrs().items():
            images.attrs[key] = value
        self._create(_OBS_TO_IMAGE, _STEP_CHUNK_ROWS, compress=True)
        _append(f[_OBS_TO_IMAGE.name], np.full(first_step, -1, dtype=np.int64))
        for col in (_FIRST_IMAGE, _N_IMAGES):
            self._create(col, _EPISODE_CHUNK_ROWS, compress=True)
            _append(f[col.name], np.zeros(self._n_episodes, dtype=np.int64))

    def _check_shapes(self, record: EpisodeRecord, n: int) -> None:
        expected: dict[str, tuple[int, ...]] = {
            "observations": (n, self.obs_size),
            "actions": (n, N_JOINTS),
            "achieved": (n,),
            "t_obs": (n,),
            "t_action": (n,),
            "policy_latency_s": (n,),
            "late_ticks": (n,),
        }
        wrong = [
            f"{name} has shape {np.shape(getattr(record, name))}, expected {shape}"
            for name, shape in expected.items()
            if np.shape(getattr(record, name)) != shape
        ]
        if record.policy_actions is not None and np.shape(record.policy_actions) != (n, N_JOINTS):
            wrong.append(
                f"policy_actions has shape {np.shape(record.policy_actions)}, "
                f"expected {(n, N_JOINTS)}"
            )
        if record.camera_images is not None:
            wrong += _recording_problems(record.camera_images, n)
        if np.shape(record.goal.position) != (3,):
            wrong.append(f"goal.position has shape {np.shape(record.goal.position)}")
        if np.shape(record.goal.orientation) != (4,):
            wrong.append(f"goal.orientation has shape {np.shape(record.goal.orientation)}")
        if wrong:
            raise ValueError(
                f"episode {record.episode_index} ({n} steps by its rewards) cannot be logged: "
                + "; ".join(wrong)
            )

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            finally:
                self._file = None

    def __enter__(self) -> EpisodeLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _recording_problems(recording: CameraRecording, n: int) -> list[str]:
    index = np.asarray(recording.obs_to_image)
    n_images = len(recording.images)
    if index.shape != (n,):
        return [f"camera_images.obs_to_image has shape {index.shape}, expected {(n,)}"]
    problems = []
    if n_images % camera_images.N_CAMERAS:
        problems.append(
            f"camera_images has {n_images} images, not whole frames of "
            f"{camera_images.N_CAMERAS} cameras"
        )
    if n and (index.min() < 0 or index.max() + camera_images.N_CAMERAS > n_images):
        problems.append(
            f"camera_images.obs_to_image points outside its {n_images} images "
            f"({index.min()} .. {index.max()})"
        )
    elif n and np.any(index % camera_images.N_CAMERAS):
        problems.append("camera_images.obs_to_image points inside a frame, not at its start")
    return problems


def append_encoded(ds: h5py.Dataset, images: list[bytes]) -> None:
    """Append encoded images to a 1-D vlen uint8 dataset."""
    if not images:
        return
    rows = np.empty(len(images), dtype=ds.dtype)
    for k, image in enumerate(images):
        rows[k] = np.frombuffer(image, dtype=np.uint8)
    old = ds.shape[0]
    ds.resize(old + len(images), axis=0)
    # not ds[old:] = rows: h5py turns images of equal lengths into a 2-D array and fails
    ds.write_direct(rows, dest_sel=np.s_[old:])


def _append(ds: h5py.Dataset, values: np.ndarray) -> None:
    n = len(values)
    if n == 0:
        return
    old = ds.shape[0]
    ds.resize(old + n, axis=0)
    ds[old:] = np.asarray(values).astype(ds.dtype, copy=False)


def _append_row(ds: h5py.Dataset, value: Any) -> None:
    old = ds.shape[0]
    ds.resize(old + 1, axis=0)
    ds[old] = value


@dataclass
class EpisodesLog:
    """Everything in an ``episodes.hdf5``; per-step arrays have N rows, per-episode E."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    timeouts: np.ndarray
    terminals: np.ndarray
    episode_ends: np.ndarray
    achieved: np.ndarray
    t_obs: np.ndarray
    t_action: np.ndarray
    policy_latency_s: np.ndarray
    late_ticks: np.ndarray
    late: np.ndarray
    episode_index: np.ndarray
    robot_id: np.ndarray
    goal_position: np.ndarray
    goal_orientation: np.ndarray
    first_step: np.ndarray
    n_steps: np.ndarray
    end: list[EpisodeEnd]
    message: list[str]
    duration_s: np.ndarray
    extra: list[dict[str, float]]
    attrs: dict[str, Any] = field(default_factory=dict)
    #: (N, 9) float32 when the job had action noise, else None
    policy_actions: np.ndarray | None = None
    #: per step, the index in the log's images (see the layout); None without images
    obs_to_image_index: np.ndarray | None = None
    #: per episode, its first image and how many it has; None without images
    first_image: np.ndarray | None = None
    n_images: np.ndarray | None = None
    #: the encoded images, when read (``read_episodes(images=True)``)
    images: list[bytes] | None = None
    #: the attributes of the images (``camera_images.image_attrs()``); empty without
    image_attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return len(self.end)

    @property
    def has_images(self) -> bool:
        """Whether the log has camera images (some of its episodes may have none)."""
        return self.obs_to_image_index is not None

    def images_of(self, i: int) -> slice:
        """Indices in the log's images of episode ``i``'s images (empty when it has none)."""
        if self.first_image is None or self.n_images is None:
            return slice(0, 0)
        start = int(self.first_image[i])
        return slice(start, start + int(self.n_images[i]))

    def camera_recording(self, i: int) -> CameraRecording | None:
        """Episode ``i``'s images as recorded, or None when it has none."""
        images = self.images_of(i)
        if images.stop == images.start or self.obs_to_image_index is None:
            return None
        if self.images is None:
            raise ValueError("the log was read without its images (read_episodes(images=False))")
        return CameraRecording(
            images=self.images[images],
            obs_to_image=self.obs_to_image_index[self.steps_of(i)] - images.start,
        )

    def steps_of(self, i: int) -> slice:
        """Rows of episode ``i`` (position in the file, not ``episode_index``)."""
        start = int(self.first_step[i])
        return slice(start, start + int(self.n_steps[i]))

    def record(self, i: int) -> EpisodeRecord:
        """Episode ``i`` as an EpisodeRecord (actions and rewards as float64 of the stored
        float32), e.g. to recompute results from a log."""
        s = self.steps_of(i)
        return EpisodeRecord(
            episode_index=int(self.episode_index[i]),
            robot_id=int(self.robot_id[i]),
            goal=Goal(
                position=self.goal_position[i].copy(),
                orientation=self.goal_orientation[i].copy(),
            ),
            observations=self.observations[s],
            actions=self.actions[s].astype(np.float64),
            rewards=self.rewards[s].astype(np.float64),
            achieved=self.achieved[s],
            t_obs=self.t_obs[s],
            t_action=self.t_action[s],
            policy_latency_s=self.policy_latency_s[s],
            late_ticks=self.late_ticks[s],
            end=self.end[i],
            message=self.message[i],
            duration_s=float(self.duration_s[i]),
            extra=dict(self.extra[i]),
            policy_actions=(
                None if self.policy_actions is None else self.policy_actions[s].astype(np.float64)
            ),
            camera_images=self.camera_recording(i),
        )


def _plain(value: Any) -> Any:
    """HDF5 attributes come back as numpy scalars; callers want JSON-ready values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _check_format(path: Path, f: h5py.File) -> dict[str, Any]:
    """The file's attributes, once the file is known to be a log of a readable layout that
    reads nothing but itself (:func:`check_layout`); ValueError says what is wrong."""
    attrs = {key: _plain(value) for key, value in f.attrs.items()}
    if attrs.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} file (format={attrs.get('format')!r})")
    version = attrs.get("layout_version")
    if version not in READABLE_LAYOUT_VERSIONS:
        raise ValueError(
            f"{path} has layout_version {version!r}; this reader knows "
            f"{', '.join(map(str, READABLE_LAYOUT_VERSIONS))}"
        )
    problems = _layout_problems(f, attrs)
    if problems:
        raise ValueError(f"{path} is not a readable episode log: " + "; ".join(problems[:10]))
    return attrs


#: per-episode rows a log may have: far above a job's episodes (at most 100), far below
#: what would exhaust a reader's memory
MAX_LOG_EPISODES = 10_000
_GROUPS = {"timing", "episodes"}
_IMAGE_COLUMNS = (_OBS_TO_IMAGE, _FIRST_IMAGE, _N_IMAGES)


def _schema(obs_size: int) -> dict[str, _Column]:
    columns = (*_step_columns(obs_size), *_EPISODE_COLUMNS, _POLICY_ACTIONS, *_IMAGE_COLUMNS)
    return {col.name: col for col in columns}


def _dtype_problem(col: _Column, dataset: h5py.Dataset) -> str | None:
    if col.dtype is _STRING:
        dtype_ok, wanted = h5py.check_string_dtype(dataset.dtype) is not None, "str"
    else:
        dtype_ok, wanted = dataset.dtype == np.dtype(col.dtype), str(np.dtype(col.dtype))
    if dtype_ok and dataset.ndim == 1 + len(col.inner) and dataset.shape[1:] == col.inner:
        return None
    return (
        f"{col.name} is {dataset.dtype} of shape {dataset.shape}, expected {wanted} rows "
        f"of shape {col.inner}"
    )


def _layout_problems(f: h5py.File, attrs: dict[str, Any]) -> list[str]:
    """What in ``f`` is not this layout: a link, external data or a filter
    (``hdf5_safety``), an object the layout does not have, a dtype or row shape that is
    not the layout's, a required dataset missing. Empty when ``f`` can be read.

    A log comes from a robot, and the server reads it (the dataset merge, the robot's
    video download): it is checked before any of its data is read."""
    found = hdf5_safety.refusals(f)
    if found:
        return found
    obs_size = attrs.get("obs_size")
    if not isinstance(obs_size, int) or not 0 < obs_size <= 10_000:
        return [f"attribute obs_size is {obs_size!r}, not a number of observation values"]
    schema = _schema(obs_size)
    for path, item in hdf5_safety.objects(f):
        if isinstance(item, h5py.Group):
            if path not in _GROUPS:
                found.append(f"{path} is a group the layout does not have")
        elif path == _IMAGES:
            if h5py.check_vlen_dtype(item.dtype) != np.dtype(np.uint8) or item.ndim != 1:
                found.append(f"{_IMAGES} is {item.dtype} {item.shape}, not encoded images")
        elif path not in schema:
            found.append(f"{path} is a dataset the layout does not have")
        else:
            problem = _dtype_problem(schema[path], item)
            if problem:
                found.append(problem)
    optional = {_POLICY_ACTIONS.name, _IMAGES, *(col.name for col in _IMAGE_COLUMNS)}
    missing = sorted(name for name in schema if name not in optional and name not in f)
    found += [f"{name} is missing" for name in missing]
    image_parts = [name in f for name in (_IMAGES, *(col.name for col in _IMAGE_COLUMNS))]
    if any(image_parts) and not all(image_parts):
        found.append(f"{_IMAGES} and its index datasets come together or not at all")
    if "episode_ends" in f and f["episode_ends"].shape[0] > MAX_LOG_EPISODES:
        found.append(f"episode_ends has {f['episode_ends'].shape[0]} rows")
    return found


def _consecutive(first: np.ndarray, counts: np.ndarray) -> bool:
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else counts
    return bool(np.all(counts >= 0) and np.all(first == starts))


def _row_problems(f: h5py.File, n_episodes: int) -> list[str]:
    """Whether the rows are where the layout puts them, before they are read: every
    per-episode dataset has the episodes, each episode starts where the one before ended
    and is at most as long as a job's may be (its images at most its steps' frames), and every step
    dataset has the steps. A log that claims more would make its reader allocate what
    it claims."""
    per_episode = [col.name for col in _EPISODE_COLUMNS]
    if _IMAGES in f:
        per_episode += [_FIRST_IMAGE.name, _N_IMAGES.name]
    short = [name for name in per_episode if f[name].shape[0] < n_episodes]
    if short:
        return [f"{', '.join(short)} have fewer rows than episode_ends"]
    first = np.asarray(f["episodes/first_step"][:n_episodes], dtype=np.int64)
    counts = np.asarray(f["episodes/n_steps"][:n_episodes], dtype=np.int64)
    # a job's episodes may be longer than its task's (``episode_length``), never longer
    # than any job may ask for
    if not _consecutive(first, counts) or np.any(counts > MAX_EPISODE_STEPS):
        return ["episodes/first_step and episodes/n_steps are not consecutive episodes"]
    n_total = int(counts.sum())
    steps = [col.name for col in _step_columns(1)]
    steps += [name for name in (_POLICY_ACTIONS.name, _OBS_TO_IMAGE.name) if name in f]
    short = [name for name in steps if f[name].shape[0] < n_total]
    if short:
        return [f"{', '.join(short)} have fewer rows than the episodes' steps"]
    if _IMAGES in f:
        first_image = np.asarray(f[_FIRST_IMAGE.name][:n_episodes], dtype=np.int64)
        n_images = np.asarray(f[_N_IMAGES.name][:n_episodes], dtype=np.int64)
        frames_ok = np.all(n_images <= counts * camera_images.N_CAMERAS)
        if not _consecutive(first_image, n_images) or not frames_ok:
            return ["episodes/first_image and episodes/n_images are not the episodes' images"]
        if f[_IMAGES].shape[0] < int(n_images.sum()):
            return [f"{_IMAGES} has fewer rows than the episodes' images"]
    return []


def _encoded(rows: np.ndarray) -> list[bytes]:
    return [np.asarray(row, dtype=np.uint8).tobytes() for row in rows]


class LogImages:
    """A log's encoded camera images, read a range at a time (the merge's way: a whole
    job's images need not fit in memory); use as a context manager."""

    def __init__(self, path: Path) -> None:
        self._file = h5py.File(path, "r")
        try:
            _check_format(Path(path), self._file)
        except BaseException:
            self._file.close()
            raise

    def read(self, images: slice) -> list[bytes]:
        """The encoded images ``images`` (e.g. ``EpisodesLog.images_of(i)``)."""
        if images.stop == images.start:
            return []
        return _encoded(self._file[_IMAGES][images])

    def __enter__(self) -> LogImages:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._file.close()


def check_log_file(path: Path, label: str | None = None) -> None:
    """ValueError unless ``path`` is an episode log :func:`read_episodes` reads, with
    nothing in it that reads another file; the message names the file ``label``
    (default: its path)."""
    name = Path(label or str(path))
    try:
        with h5py.File(path, "r") as f:
            _check_format(name, f)
            problems = _row_problems(f, int(f["episode_ends"].shape[0]))
    except OSError as error:
        raise ValueError(f"{name} is not an HDF5 file ({error})") from None
    if problems:
        raise ValueError(f"{name} is not a readable episode log: " + "; ".join(problems))


def read_episodes(path: Path, images: bool = True) -> EpisodesLog:
    """Read a whole log, also one whose writer died: only fully written episodes appear.

    ``images=False`` leaves the encoded images on disk (``EpisodesLog.images`` None; read
    them with :class:`LogImages`); their indices are read either way."""
    with h5py.File(path, "r") as f:
        attrs = _check_format(Path(path), f)
        # episode_ends is grown last, so its length counts the episodes written completely.
        n_episodes = int(f["episode_ends"].shape[0])
        problems = _row_problems(f, n_episodes)
        if problems:
            raise ValueError(f"{path} is not a readable episode log: " + "; ".join(problems))
        first = np.asarray(f["episodes/first_step"][:n_episodes], dtype=np.int64)
        counts = np.asarray(f["episodes/n_steps"][:n_episodes], dtype=np.int64)
        n_total = int(first[-1] + counts[-1]) if n_episodes else 0

        def steps(name: str) -> np.ndarray:
            return np.asarray(f[name][:n_total])

        def per_episode(name: str) -> np.ndarray:
            return np.asarray(f[name][:n_episodes])

        def strings(name: str) -> list[str]:
            return [str(s) for s in f[name].asstr()[:n_episodes]]

        optional: dict[str, Any] = {}
        if _POLICY_ACTIONS.name in f:
            optional["policy_actions"] = steps(_POLICY_ACTIONS.name)
        if _IMAGES in f:
            first_image = per_episode(_FIRST_IMAGE.name)
            n_images = per_episode(_N_IMAGES.name)
            optional["obs_to_image_index"] = steps(_OBS_TO_IMAGE.name)
            optional["first_image"] = first_image
            optional["n_images"] = n_images
            optional["image_attrs"] = {
                key: _plain(value)
                for key, value in f[_IMAGES].attrs.items()
                if key != "description"
            }
            if images:
                n_written = int(first_image[-1] + n_images[-1]) if n_episodes else 0
                optional["images"] = _encoded(f[_IMAGES][:n_written]) if n_written else []

        return EpisodesLog(
            observations=steps("observations"),
            actions=steps("actions"),
            rewards=steps("rewards"),
            timeouts=steps("timeouts"),
            terminals=steps("terminals"),
            episode_ends=per_episode("episode_ends"),
            achieved=steps("achieved"),
            t_obs=steps("timing/t_obs"),
            t_action=steps("timing/t_action"),
            policy_latency_s=steps("timing/policy_latency_s"),
            late_ticks=steps("timing/late_ticks"),
            late=steps("timing/late"),
            episode_index=per_episode("episodes/index"),
            robot_id=per_episode("episodes/robot_id"),
            goal_position=per_episode("episodes/goal_position"),
            goal_orientation=per_episode("episodes/goal_orientation"),
            first_step=first,
            n_steps=counts,
            end=[EpisodeEnd(s) for s in strings("episodes/end")],
            message=strings("episodes/message"),
            duration_s=per_episode("episodes/duration_s"),
            extra=[
                {k: float(v) for k, v in json.loads(s).items()} for s in strings("episodes/extra")
            ],
            attrs=attrs,
            **optional,
        )
