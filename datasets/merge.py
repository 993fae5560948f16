"""Many jobs' episode logs merged into one dataset, streaming.

In the output folder, for a dataset ``NAME``:

- ``NAME.zarr``: a Zarr (format 2) group in an LMDB store, the layout that
  ``trifinger_rl_datasets.TriFingerDatasetEnv.get_dataset(zarr_path=...)`` and
  ``get_dataset_stats`` read unchanged: ``observations`` (N, obs) float32, ``actions``
  (N, 9) float32, ``rewards`` (N,) float32, ``timeouts`` (N,) bool and ``episode_ends``
  (E,) int64, the row of each episode's last step. The dtypes are the episode log's.
  The reader opens ``zarr.LMDBStore``, which zarr 3 no longer has: the project pins
  ``zarr<3`` where datasets are written or read.
  With camera images, also ``images`` (M,) object: the encoded images
  (``camera_images.py``: one ``bytes`` per element, what the loader's
  ``np.frombuffer`` takes), in chunks of ``IMAGE_CHUNK_ROWS``, with the attributes of
  ``camera_images.image_attrs()``; and ``obs_to_image_index`` (N,) int64, per step the
  index in ``images`` of the first camera's image of the frame its observation showed.
  The root's attribute ``metadata`` is the ``metadata`` the merge was given.
- ``NAME.hdf5``: the same arrays under their D4RL keys, plus ``terminals`` (all False,
  as D4RL leaves them), the per-episode provenance (``episodes/job_id``, ``robot``,
  ``commit``, ``goal_position``, ``goal_orientation``, ``self_test_passed``), with
  action noise ``policy_actions`` (N, 9) float32 (the policy's actions before the noise),
  with camera images ``images`` (M,) vlen uint8 and ``obs_to_image_index``; the
  ``metadata`` as root attributes (strings, numbers and booleans as they are, anything
  else as JSON text).
- ``card/``: the dataset card (``card.py``): ``README.md``, ``stats.json`` and figures.
- ``minari/NAME-v0``: a Minari dataset (``minari_export.py``: ``minari.load_dataset``
  with ``MINARI_DATASETS_PATH`` set to the ``minari`` folder).

Only completed episodes are merged (a dataset's episodes all have the task's length);
:class:`MergeStats` counts those left out, and their images are not copied. The merge
includes every source it is given, also one whose self-test failed (the caller chooses;
the flag goes into the provenance). Camera images and policy actions are all or nothing:
when the first merged episode has them every merged episode must, and the other way
round; a mix is refused (ValueError) rather than giving the loader a dataset in which
steps lack images.

Memory is bounded whatever the size of the campaign: one job's log is read at a time
(its images a chunk at a time), and rows go out in whole chunks of ``CHUNK_ROWS``
(images in chunks of ``IMAGE_CHUNK_ROWS``). Both outputs are written under a temporary
name in the output folder and renamed once complete, so a reader never sees half a
dataset.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numcodecs
import numpy as np
import zarr

from trifinger_cluster.policy_interface.tasks import get_task

from . import camera_images
from .card import DatasetCard
from .episode_log import EpisodesLog, LogImages, append_encoded, read_episodes
from .minari_export import episode_buffer, minari_id, write_minari
from .records import EpisodeEnd

#: rows per chunk of the step arrays: 16,384 Push steps are 6.4 MB of observations
CHUNK_ROWS = 16_384
#: the arrays the reference loader reads, in the order they are written
STEP_ARRAYS = ("observations", "actions", "rewards", "timeouts")
#: encoded images per chunk of ``images``: 32 frames of 3 cameras, a few MB
IMAGE_CHUNK_ROWS = 96
IMAGE_INDEX = "obs_to_image_index"
POLICY_ACTIONS = "policy_actions"
_PARTIAL = ".partial-"


@dataclass(frozen=True)
class EpisodeSource:
    """One job's episode log and where it came from."""

    path: Path
    job_id: int
    robot: str
    commit: str
    #: the post-job self-test of the job's robot passed (the provenance records it)
    self_test_passed: bool = True


@dataclass
class MergeStats:
    n_jobs: int = 0
    n_episodes: int = 0
    n_transitions: int = 0
    #: episodes left out because they did not complete, by how they ended
    left_out: dict[str, int] = field(default_factory=dict)


class _StepBuffer:
    """Rows of the step arrays waiting to fill a chunk."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.parts: dict[str, list[np.ndarray]] = {name: [] for name in names}
        self.rows = 0

    def add(self, arrays: dict[str, np.ndarray]) -> None:
        for name in self.names:
            self.parts[name].append(arrays[name])
        self.rows += len(arrays["rewards"])

    def take(self, rows: int) -> dict[str, np.ndarray]:
        """The first ``rows`` rows; the rest stays."""
        joined = {name: np.concatenate(parts) for name, parts in self.parts.items()}
        self.parts = {name: [joined[name][rows:]] for name in self.names}
        self.rows -= rows
        return {name: joined[name][:rows] for name in self.names}


def _object_array(images: list[bytes]) -> np.ndarray:
    array = np.empty(len(images), dtype=object)
    for k, image in enumerate(images):
        array[k] = image
    return array


def _h5_attr(value: Any) -> Any:
    """An HDF5 attribute for a metadata value: JSON text unless a plain scalar."""
    if isinstance(value, str | bool | int | float):
        return value
    return json.dumps(value)


#: reads a log's encoded images (``LogImages.read``)
ImageReader = Callable[[slice], list[bytes]]


class DatasetWriter:
    """Appends episodes to ``NAME.zarr`` and ``NAME.hdf5`` in ``out_dir``; use as a context
    manager. Nothing appears under the final names unless it exits without an error.

    Whether the dataset has camera images and policy actions is set by its first episode
    (:meth:`add_episode` refuses a later episode that differs)."""

    def __init__(
        self,
        out_dir: Path,
        name: str,
        obs_size: int,
        n_actions: int,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.obs_size = obs_size
        self.n_actions = n_actions
        self.final_zarr = self.out_dir / f"{name}.zarr"
        self.final_hdf5 = self.out_dir / f"{name}.hdf5"
        self.tmp_zarr = self.out_dir / f"{_PARTIAL}{name}.zarr"
        self.tmp_hdf5 = self.out_dir / f"{_PARTIAL}{name}.hdf5"
        shutil.rmtree(self.tmp_zarr, ignore_errors=True)
        self.tmp_hdf5.unlink(missing_ok=True)
        with warnings.catch_warnings():
            # deprecated in zarr 2, gone in 3: but it is the store the reference loader opens
            warnings.filterwarnings("ignore", "The LMDBStore is deprecated", FutureWarning)
            # writemap off: pages go out with write(), so the file grows with the data
            # (not to LMDB's whole address space) and the merge's memory does not grow
            # with the store (written pages would stay mapped into the process); lock
            # off: nobody else opens the store before it is renamed
            self.store = zarr.LMDBStore(str(self.tmp_zarr), writemap=False, lock=False)
        self.root = zarr.group(store=self.store, overwrite=True)
        self.h5 = h5py.File(self.tmp_hdf5, "w")
        metadata = dict(metadata or {})
        self.root.attrs["metadata"] = metadata
        for key, value in metadata.items():
            self.h5.attrs[key] = _h5_attr(value)
        self.zarr_arrays: dict[str, Any] = {}
        self.h5_arrays: dict[str, h5py.Dataset] = {}
        #: set by the first episode: whether the dataset has camera images / policy actions
        self.with_images: bool | None = None
        self.with_policy_actions: bool | None = None
        self.buffer = _StepBuffer(STEP_ARRAYS)
        self.image_buffer: list[bytes] = []
        self.n_rows = 0
        self.n_images = 0
        self.episode_ends: list[int] = []
        self.provenance: dict[str, list[Any]] = {
            "job_id": [],
            "robot": [],
            "commit": [],
            "goal_position": [],
            "goal_orientation": [],
            "self_test_passed": [],
        }

    def _start(self, with_images: bool, with_policy_actions: bool) -> None:
        """Create the step arrays, once the first episode says which there are."""
        self.with_images, self.with_policy_actions = with_images, with_policy_actions
        shapes: dict[str, tuple[tuple[int, ...], Any]] = {
            "observations": ((self.obs_size,), np.float32),
            "actions": ((self.n_actions,), np.float32),
            "rewards": ((), np.float32),
            "timeouts": ((), np.bool_),
        }
        if with_images:
            shapes[IMAGE_INDEX] = ((), np.int64)
        for key, (inner, dtype) in shapes.items():
            self.zarr_arrays[key] = self.root.create_dataset(
                key, shape=(0, *inner), chunks=(CHUNK_ROWS, *inner), dtype=dtype
            )
            self.h5_arrays[key] = self._h5_array(key, inner, dtype, CHUNK_ROWS)
        self.h5_arrays["terminals"] = self._h5_array("terminals", (), np.bool_, CHUNK_ROWS)
        if with_policy_actions:
            # D4RL file only: the store keeps the loader's arrays
            inner = (self.n_actions,)
            self.h5_arrays[POLICY_ACTIONS] = self._h5_array(
                POLICY_ACTIONS, inner, np.float32, CHUNK_ROWS
            )
        self.buffer = _StepBuffer(
            tuple(shapes) + ((POLICY_ACTIONS,) if with_policy_actions else ())
        )
        if with_images:
            self.zarr_images = self.root.create_dataset(
                "images",
                shape=(0,),
                chunks=(IMAGE_CHUNK_ROWS,),
                dtype=object,
                object_codec=numcodecs.VLenBytes(),
                # PNGs do not compress further
                compressor=None,
            )
            self.h5_images = self.h5.create_dataset(
                "images",
                shape=(0,),
                maxshape=(None,),
                chunks=(IMAGE_CHUNK_ROWS,),
                dtype=h5py.vlen_dtype(np.dtype(np.uint8)),
            )
            for key, value in camera_images.image_attrs().items():
                self.zarr_images.attrs[key] = value
                self.h5_images.attrs[key] = value

    def _h5_array(self, key: str, inner: tuple[int, ...], dtype: Any, chunk: int) -> h5py.Dataset:
        return self.h5.create_dataset(
            key,
            shape=(0, *inner),
            maxshape=(None, *inner),
            chunks=(chunk, *inner),
            dtype=dtype,
            compression="gzip",
            compression_opts=4,
        )

    def add_episode(
        self,
        log: EpisodesLog,
        i: int,
        source: EpisodeSource,
        read_images: ImageReader | None = None,
    ) -> None:
        """Append episode ``i`` of ``log``; ``read_images`` reads the log's images (needed
        when the episode has some)."""
        images = log.images_of(i)
        has_images = images.stop > images.start
        has_policy_actions = log.policy_actions is not None
        if self.with_images is None:
            self._start(has_images, has_policy_actions)
        where = f"job {source.job_id} episode {int(log.episode_index[i])}"
        if has_images != self.with_images:
            raise ValueError(
                f"{where} {'has' if has_images else 'has no'} camera images, unlike the "
                "episodes merged before it: a dataset has images for every step or for "
                "none, so merge the jobs that recorded images apart from those that did not"
            )
        if has_policy_actions != self.with_policy_actions:
            raise ValueError(
                f"{where} {'has' if has_policy_actions else 'has no'} policy actions (action "
                "noise), unlike the episodes merged before it: merge the jobs with action "
                "noise apart from those without"
            )
        rows = log.steps_of(i)
        arrays = {name: getattr(log, name)[rows] for name in STEP_ARRAYS}
        if has_policy_actions:
            assert log.policy_actions is not None
            arrays[POLICY_ACTIONS] = log.policy_actions[rows]
        if has_images:
            assert log.obs_to_image_index is not None
            index = log.obs_to_image_index[rows]
            arrays[IMAGE_INDEX] = index - images.start + self.n_images
            self._copy_images(images, read_images, where)
        self.buffer.add(arrays)
        self.n_rows += rows.stop - rows.start
        self.episode_ends.append(self.n_rows - 1)
        self.provenance["job_id"].append(source.job_id)
        self.provenance["robot"].append(source.robot)
        self.provenance["commit"].append(source.commit)
        self.provenance["goal_position"].append(log.goal_position[i])
        self.provenance["goal_orientation"].append(log.goal_orientation[i])
        self.provenance["self_test_passed"].append(source.self_test_passed)
        while self.buffer.rows >= CHUNK_ROWS:
            self._write(self.buffer.take(CHUNK_ROWS))

    def _copy_images(self, images: slice, read_images: ImageReader | None, where: str) -> None:
        if read_images is None:
            raise ValueError(f"{where} has camera images but no reader was given for them")
        for start in range(images.start, images.stop, IMAGE_CHUNK_ROWS):
            stop = min(start + IMAGE_CHUNK_ROWS, images.stop)
            self.image_buffer += read_images(slice(start, stop))
            self.n_images += stop - start
            while len(self.image_buffer) >= IMAGE_CHUNK_ROWS:
                self._write_images(IMAGE_CHUNK_ROWS)

    def _write_images(self, n: int) -> None:
        chunk, self.image_buffer = self.image_buffer[:n], self.image_buffer[n:]
        self.zarr_images.append(_object_array(chunk))
        append_encoded(self.h5_images, chunk)

    def _write(self, arrays: dict[str, np.ndarray]) -> None:
        for name in self.buffer.names:
            if name in self.zarr_arrays:
                self.zarr_arrays[name].append(arrays[name])
            _h5_append(self.h5_arrays[name], arrays[name])
        _h5_append(self.h5_arrays["terminals"], np.zeros(len(arrays["rewards"]), np.bool_))

    def _finish(self) -> None:
        if self.with_images is None:
            self._start(with_images=False, with_policy_actions=False)
        if self.buffer.rows:
            self._write(self.buffer.take(self.buffer.rows))
        if self.image_buffer:
            self._write_images(len(self.image_buffer))
        ends = np.asarray(self.episode_ends, dtype=np.int64)
        self.root.create_dataset("episode_ends", data=ends, chunks=(max(1, len(ends)),))
        self.h5.create_dataset("episode_ends", data=ends)
        episodes = self.h5.create_group("episodes")
        strings = h5py.string_dtype(encoding="utf-8")
        episodes.create_dataset("job_id", data=np.asarray(self.provenance["job_id"], np.int64))
        episodes.create_dataset(
            "self_test_passed", data=np.asarray(self.provenance["self_test_passed"], np.bool_)
        )
        for key in ("robot", "commit"):
            episodes.create_dataset(key, data=self.provenance[key], dtype=strings)
        for key in ("goal_position", "goal_orientation"):
            values = self.provenance[key]
            width = 3 if key == "goal_position" else 4
            data = np.asarray(values, np.float64) if values else np.zeros((0, width))
            episodes.create_dataset(key, data=data)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None:
                self._finish()
                self.store.flush()
        finally:
            self.h5.close()
            self.store.close()
        if exc_type is not None:
            shutil.rmtree(self.tmp_zarr, ignore_errors=True)
            self.tmp_hdf5.unlink(missing_ok=True)
            return
        for tmp, final in ((self.tmp_zarr, self.final_zarr), (self.tmp_hdf5, self.final_hdf5)):
            if final.is_dir():
                shutil.rmtree(final)
            os.replace(tmp, final)


def _h5_append(dataset: h5py.Dataset, values: np.ndarray) -> None:
    start = dataset.shape[0]
    dataset.resize(start + len(values), axis=0)
    dataset[start:] = values


def merge(
    sources: Iterable[EpisodeSource],
    out_dir: Path,
    name: str,
    minari: bool = True,
    description: str = "",
    author: str = "trifinger-cluster",
    code_permalink: str | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> MergeStats:
    """Merge the completed episodes of ``sources`` (in that order) into ``NAME.zarr``,
    ``NAME.hdf5`` and (``minari``) the Minari dataset ``minari/NAME-v0`` in ``out_dir``.

    ``metadata`` (JSON values: campaign, policy repository, action noise, whether images,
    ...) goes into the store's and the HDF5 file's attributes, the card and the Minari
    dataset's description. One pass: each job's log is read once, and every episode goes
    to all outputs before the next log is read."""
    sources = list(sources)
    if not sources:
        raise ValueError("no episode log to merge")
    metadata = dict(metadata or {})
    try:
        metadata_text = json.dumps(metadata, sort_keys=True)
    except TypeError as error:
        raise ValueError(f"metadata must be JSON values: {error}") from None
    out_dir = Path(out_dir)
    first: EpisodesLog | None = read_episodes(sources[0].path, images=False)
    assert first is not None
    obs_size, n_actions = first.observations.shape[1], first.actions.shape[1]
    card = DatasetCard(name, get_task(str(first.attrs["task"])), metadata=metadata)
    stats = MergeStats()
    minari_tmp = out_dir / f"{_PARTIAL}minari"
    shutil.rmtree(minari_tmp, ignore_errors=True)

    def completed(writer: DatasetWriter) -> Iterator[tuple[EpisodesLog, int]]:
        nonlocal first
        for source in sources:
            if first is not None:
                log, first = first, None  # read already, for the sizes
            else:
                log = read_episodes(source.path, images=False)
            stats.n_jobs += 1
            with contextlib.ExitStack() as stack:
                images = stack.enter_context(LogImages(source.path)) if log.has_images else None
                for i in range(log.n_episodes):
                    if log.end[i] is not EpisodeEnd.COMPLETED:
                        end = log.end[i].value
                        stats.left_out[end] = stats.left_out.get(end, 0) + 1
                        continue
                    writer.add_episode(log, i, source, images.read if images else None)
                    if images is not None and card.first_frame is None:
                        first_image = log.images_of(i).start
                        frame = images.read(
                            slice(first_image, first_image + camera_images.N_CAMERAS)
                        )
                        card.first_frame = np.stack([camera_images.decode_image(b) for b in frame])
                    card.add(
                        log,
                        i,
                        source.job_id,
                        source.robot,
                        source.commit,
                        self_test_passed=source.self_test_passed,
                    )
                    stats.n_episodes += 1
                    stats.n_transitions += int(log.n_steps[i])
                    yield log, i

    if metadata:
        description = f"{description}\n\nmetadata: {metadata_text}".strip()
    try:
        with DatasetWriter(out_dir, name, obs_size, n_actions, metadata) as writer:
            episodes = completed(writer)
            if minari:
                write_minari(
                    minari_tmp,
                    name,
                    obs_size,
                    n_actions,
                    (episode_buffer(log, i) for log, i in episodes),
                    description,
                    author,
                    code_permalink,
                )
            else:
                for _ in episodes:
                    pass
            card.n_images = writer.n_images
    except BaseException:
        shutil.rmtree(minari_tmp, ignore_errors=True)
        raise
    card.left_out = dict(stats.left_out)
    card_tmp = out_dir / f"{_PARTIAL}card"
    shutil.rmtree(card_tmp, ignore_errors=True)
    card.write(card_tmp)
    shutil.rmtree(out_dir / "card", ignore_errors=True)
    os.replace(card_tmp, out_dir / "card")
    if minari:
        final = out_dir / "minari"
        shutil.rmtree(final / minari_id(name), ignore_errors=True)
        final.mkdir(exist_ok=True)
        os.replace(minari_tmp / minari_id(name), final / minari_id(name))
        shutil.rmtree(minari_tmp, ignore_errors=True)
    return stats
