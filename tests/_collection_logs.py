"""Episode logs for the collection tests: what a robot's worker uploads as a job's
``episodes.hdf5`` (synthetic episodes, written with the worker's own log writer), and
the arrays a dataset merged from such logs must hold."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from trifinger_cluster.datasets.episode_log import EpisodeLogWriter, read_episodes
from trifinger_cluster.datasets.merge import STEP_ARRAYS
from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.tasks import PUSH

#: Push's flat observation
OBS_SIZE = 97


def _record(index: int, steps: int, rng: np.random.Generator, end: EpisodeEnd) -> EpisodeRecord:
    n = steps if end is EpisodeEnd.COMPLETED else max(1, steps // 3)
    t_obs = np.arange(n, dtype=np.int64) * 20
    return EpisodeRecord(
        episode_index=index,
        robot_id=1,
        goal=Goal(position=rng.uniform(-0.1, 0.1, 3), orientation=np.array([0, 0, 0, 1.0])),
        observations=rng.uniform(-0.05, 0.05, size=(n, OBS_SIZE)).astype(np.float32),
        actions=rng.uniform(-0.397, 0.397, size=(n, 9)),
        rewards=rng.uniform(0, 1, size=n),
        achieved=rng.uniform(size=n) > 0.7,
        t_obs=t_obs,
        t_action=t_obs + 10,
        policy_latency_s=np.full(n, 0.002),
        late_ticks=np.zeros(n, np.int32),
        end=end,
        message="" if end is EpisodeEnd.COMPLETED else "policy crashed",
        duration_s=0.2,
    )


def write_job_log(path: Path, seed: int, ends: list[EpisodeEnd], steps: int) -> bytes:
    """A Push job's episode log at ``path`` (episodes of ``steps`` steps, ending as
    ``ends`` says); returns its bytes, as the worker uploads them."""
    rng = np.random.default_rng(seed)
    with EpisodeLogWriter(path, PUSH, robot_id=1, obs_size=OBS_SIZE) as writer:
        for index, end in enumerate(ends):
            writer.write_episode(_record(index, steps, rng, end))
    return path.read_bytes()


def completed_steps(logs: list[Path]) -> dict[str, np.ndarray]:
    """The completed episodes of the logs, in order, concatenated: the merged dataset's
    step arrays, plus ``n_episodes`` (one value)."""
    parts: dict[str, list[np.ndarray]] = {name: [] for name in STEP_ARRAYS}
    n_episodes = 0
    for path in logs:
        log = read_episodes(path, images=False)
        for i in range(log.n_episodes):
            if log.end[i] is not EpisodeEnd.COMPLETED:
                continue
            n_episodes += 1
            for name in STEP_ARRAYS:
                parts[name].append(getattr(log, name)[log.steps_of(i)])
    arrays = {name: np.concatenate(p) for name, p in parts.items()}
    arrays["n_episodes"] = np.asarray(n_episodes)
    return arrays
