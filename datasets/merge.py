"""Many jobs' episode logs merged into one dataset, streaming.

In the output folder, for a dataset ``NAME``:

- ``NAME.zarr``: a Zarr (format 2) group in an LMDB store, the layout that
  ``trifinger_rl_datasets.TriFingerDatasetEnv.get_dataset(zarr_path=...)`` and
  ``get_dataset_stats`` read unchanged: ``observations`` (N, obs) float32, ``actions``
  (N, 9) float32, ``rewards`` (N,) float32, ``timeouts`` (N,) bool and ``episode_ends``
  (E,) int64, the row of each episode's last step. The dtypes are the episode log's.
  The reader opens ``zarr.LMDBStore``, which zarr 3 no longer has: the project pins
  ``zarr<3`` where datasets are written or read.
- ``NAME.hdf5``: the same arrays under their D4RL keys, plus ``terminals`` (all False,
  as D4RL leaves them) and the per-episode provenance (``episodes/job_id``, ``robot``,
  ``commit``, ``goal_position``, ``goal_orientation``).
- ``card/``: the dataset card (``card.py``): ``README.md``, ``stats.json`` and figures.
- ``minari/NAME-v0``: a Minari dataset (``minari_export.py``: ``minari.load_dataset``
  with ``MINARI_DATASETS_PATH`` set to the ``minari`` folder).

Only completed episodes are merged (a dataset's episodes all have the task's length);
:class:`MergeStats` counts those left out. Memory is bounded whatever the size of the
campaign: one job's log is read at a time, and rows go out in whole chunks of
``CHUNK_ROWS``. Both outputs are written under a temporary name in the output folder and
renamed once complete, so a reader never sees half a dataset.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np
import zarr

from trifinger_cluster.policy_interface.tasks import get_task

from .card import DatasetCard
from .episode_log import EpisodesLog, read_episodes
from .minari_export import episode_buffer, minari_id, write_minari
from .records import EpisodeEnd

#: rows per chunk of the step arrays: 16,384 Push steps are 6.4 MB of observations
CHUNK_ROWS = 16_384
#: the arrays the reference loader reads, in the order they are written
STEP_ARRAYS = ("observations", "actions", "rewards", "timeouts")
_PARTIAL = ".partial-"


@dataclass(frozen=True)
class EpisodeSource:
    """One job's episode log and where it came from."""

    path: Path
    job_id: int
    robot: str
    commit: str


@dataclass
class MergeStats:
    n_jobs: int = 0
    n_episodes: int = 0
    n_transitions: int = 0
    #: episodes left out because they did not complete, by how they ended
    left_out: dict[str, int] = field(default_factory=dict)


class _StepBuffer:
    """Rows of the step arrays waiting to fill a chunk."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {name: [] for name in STEP_ARRAYS}
        self.rows = 0

    def add(self, arrays: dict[str, np.ndarray]) -> None:
        for name in STEP_ARRAYS:
            self.parts[name].append(arrays[name])
        self.rows += len(arrays["rewards"])

    def take(self, rows: int) -> dict[str, np.ndarray]:
        """The first ``rows`` rows; the rest stays."""
        joined = {name: np.concatenate(parts) for name, parts in self.parts.items()}
        self.parts = {name: [joined[name][rows:]] for name in STEP_ARRAYS}
        self.rows -= rows
        return {name: joined[name][:rows] for name in STEP_ARRAYS}


class DatasetWriter:
    """Appends episodes to ``NAME.zarr`` and ``NAME.hdf5`` in ``out_dir``; use as a context
    manager. Nothing appears under the final names unless it exits without an error."""

    def __init__(self, out_dir: Path, name: str, obs_size: int, n_actions: int) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.name = name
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
        shapes = {
            "observations": ((obs_size,), np.float32),
            "actions": ((n_actions,), np.float32),
            "rewards": ((), np.float32),
            "timeouts": ((), np.bool_),
        }
        self.zarr_arrays: dict[str, Any] = {}
        self.h5_arrays: dict[str, h5py.Dataset] = {}
        for key, (inner, dtype) in shapes.items():
            self.zarr_arrays[key] = self.root.create_dataset(
                key, shape=(0, *inner), chunks=(CHUNK_ROWS, *inner), dtype=dtype
            )
            self.h5_arrays[key] = self._h5_array(key, inner, dtype, CHUNK_ROWS)
        self.h5_arrays["terminals"] = self._h5_array("terminals", (), np.bool_, CHUNK_ROWS)
        self.buffer = _StepBuffer()
        self.n_rows = 0
        self.episode_ends: list[int] = []
        self.provenance: dict[str, list[Any]] = {
            "job_id": [],
            "robot": [],
            "commit": [],
            "goal_position": [],
            "goal_orientation": [],
        }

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

    def add_episode(self, log: EpisodesLog, i: int, source: EpisodeSource) -> None:
        rows = log.steps_of(i)
        self.buffer.add({name: getattr(log, name)[rows] for name in STEP_ARRAYS})
        self.n_rows += rows.stop - rows.start
        self.episode_ends.append(self.n_rows - 1)
        self.provenance["job_id"].append(source.job_id)
        self.provenance["robot"].append(source.robot)
        self.provenance["commit"].append(source.commit)
        self.provenance["goal_position"].append(log.goal_position[i])
        self.provenance["goal_orientation"].append(log.goal_orientation[i])
        while self.buffer.rows >= CHUNK_ROWS:
            self._write(self.buffer.take(CHUNK_ROWS))

    def _write(self, arrays: dict[str, np.ndarray]) -> None:
        for name in STEP_ARRAYS:
            self.zarr_arrays[name].append(arrays[name])
            _h5_append(self.h5_arrays[name], arrays[name])
        _h5_append(self.h5_arrays["terminals"], np.zeros(len(arrays["rewards"]), np.bool_))

    def _finish(self) -> None:
        if self.buffer.rows:
            self._write(self.buffer.take(self.buffer.rows))
        ends = np.asarray(self.episode_ends, dtype=np.int64)
        self.root.create_dataset("episode_ends", data=ends, chunks=(max(1, len(ends)),))
        self.h5.create_dataset("episode_ends", data=ends)
        episodes = self.h5.create_group("episodes")
        strings = h5py.string_dtype(encoding="utf-8")
        episodes.create_dataset("job_id", data=np.asarray(self.provenance["job_id"], np.int64))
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
) -> MergeStats:
    """Merge the completed episodes of ``sources`` (in that order) into ``NAME.zarr``,
    ``NAME.hdf5`` and (``minari``) the Minari dataset ``minari/NAME-v0`` in ``out_dir``.

    One pass: each job's log is read once, and every episode goes to all outputs before
    the next log is read."""
    sources = list(sources)
    if not sources:
        raise ValueError("no episode log to merge")
    out_dir = Path(out_dir)
    first: EpisodesLog | None = read_episodes(sources[0].path)
    assert first is not None
    obs_size, n_actions = first.observations.shape[1], first.actions.shape[1]
    card = DatasetCard(name, get_task(str(first.attrs["task"])))
    stats = MergeStats()
    minari_tmp = out_dir / f"{_PARTIAL}minari"
    shutil.rmtree(minari_tmp, ignore_errors=True)

    def completed(writer: DatasetWriter) -> Iterator[tuple[EpisodesLog, int]]:
        nonlocal first
        for source in sources:
            if first is not None:
                log, first = first, None  # read already, for the sizes
            else:
                log = read_episodes(source.path)
            stats.n_jobs += 1
            for i in range(log.n_episodes):
                if log.end[i] is not EpisodeEnd.COMPLETED:
                    end = log.end[i].value
                    stats.left_out[end] = stats.left_out.get(end, 0) + 1
                    continue
                writer.add_episode(log, i, source)
                card.add(log, i, source.job_id, source.robot, source.commit)
                stats.n_episodes += 1
                stats.n_transitions += int(log.n_steps[i])
                yield log, i

    try:
        with DatasetWriter(out_dir, name, obs_size, n_actions) as writer:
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
