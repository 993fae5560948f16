"""The merged episodes as a Minari dataset (``minari.load_dataset`` reads it).

Minari stores an episode as ``observations`` with one row more than ``actions``: the
observation after the last action. The episode log holds the observation each action
was chosen from, and not the one after the last action, so a Minari episode of a log
episode of N steps has N observations and N - 1 transitions (action, reward of steps
0 .. N-2); the last step's action and reward are in the Zarr and D4RL outputs only.
``truncations`` is True on the last transition of an episode that ran to its length, as
the task's time limit ends it; ``terminations`` stays False (the tasks have no terminal
state).

Minari finds datasets under ``MINARI_DATASETS_PATH``: a reader sets it to the folder
the dataset was written to (the ``minari`` folder of a build).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np

from .episode_log import EpisodesLog

#: the Minari id's version suffix: a rebuild of a dataset is a new folder
VERSION_SUFFIX = "-v0"


#: what Minari allows in a dataset id's name (letters, digits, ``_`` and ``-``)
_NOT_IN_MINARI_ID = re.compile(r"[^-\w]")


def minari_id(name: str) -> str:
    """The Minari id of the dataset ``name``: each character Minari refuses (``.``,
    ``+``, which dataset names may hold) becomes ``_``; e.g. ``push.sim+noise-v0`` ->
    ``push_sim_noise-v0``."""
    return f"{_NOT_IN_MINARI_ID.sub('_', name)}{VERSION_SUFFIX}"


@contextlib.contextmanager
def datasets_root(path: Path) -> Iterator[None]:
    """Minari's dataset folder (an environment variable it reads) set to ``path``."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def episode_buffer(log: EpisodesLog, i: int) -> object:
    """Episode ``i`` of ``log`` as Minari's EpisodeBuffer."""
    from minari.data_collector import EpisodeBuffer

    rows = log.steps_of(i)
    n = rows.stop - rows.start
    transitions = max(0, n - 1)
    truncations = np.zeros(transitions, dtype=bool)
    if transitions:
        truncations[-1] = bool(log.timeouts[rows.stop - 1])
    return EpisodeBuffer(
        observations=log.observations[rows],
        actions=log.actions[rows][:transitions],
        rewards=log.rewards[rows][:transitions].astype(np.float64).tolist(),
        terminations=[False] * transitions,
        truncations=truncations.tolist(),
        infos={},
    )


def write_minari(
    root: Path,
    name: str,
    obs_size: int,
    n_actions: int,
    episodes: Iterable[object],
    description: str,
    author: str,
    code_permalink: str | None,
) -> None:
    """Write ``episodes`` (EpisodeBuffers, consumed one by one) as the Minari dataset
    ``minari_id(name)`` under ``root``."""
    import minari

    box = gym.spaces.Box
    with datasets_root(root):
        minari.create_dataset_from_buffers(
            dataset_id=minari_id(name),
            buffer=episodes,  # any iterable: it is only iterated, one episode at a time
            observation_space=box(-np.inf, np.inf, (obs_size,), np.float32),
            action_space=box(-np.inf, np.inf, (n_actions,), np.float32),
            algorithm_name="trifinger-cluster data-collection campaign",
            author=author,
            author_email=None,
            code_permalink=code_permalink,
            description=description,
            data_format="hdf5",
        )
