"""Merging a data-collection campaign at the paper's Push scale: 480 jobs x 8 episodes x
750 steps = 3,840 episodes, 2.88 M transitions, into the Zarr/LMDB store and the D4RL
HDF5 file (``datasets/merge.py``). Figures: transitions per second, wall time, output
sizes, and the merging process's peak RSS (target: <= 500 MiB whatever the campaign's
size).

The job logs are real ``episodes.hdf5`` files written by the worker's own
``EpisodeLogWriter``, generated first in a child process (so that its memory is not
counted): smooth synthetic trajectories (sines plus noise), which compress about as a
robot's do. ``--logs DIR`` keeps them for another run.

``--images``: Lift jobs that recorded camera images (defaults 10 jobs x 2 episodes x
1,500 steps, a frame every 5 steps as the 10 Hz cameras give): smooth synthetic frames
encoded by ``camera_images.encode_frame`` (16 distinct frames, cycled: the merge copies
bytes, whatever they show). The baseline is reading the same images from the job logs
(``LogImages``), in the same run.

    python bench/dataset_merge.py [--jobs 480] [--episodes 8] [--steps 750] [--logs DIR]
    python bench/dataset_merge.py --images [--jobs 10] [--episodes 2] [--steps 1500]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

OBS_SIZE = 97
LIFT_OBS_SIZE = 139
#: policy steps per camera frame: 20 ms steps, 10 Hz cameras
STEPS_PER_FRAME = 5
N_DISTINCT_FRAMES = 16


def encoded_frames(rng: np.random.Generator) -> list[list[bytes]]:
    from trifinger_cluster.datasets import camera_images

    y, x = np.mgrid[0:270, 0:270] / 270.0
    planes = np.stack([x, y, x * y], axis=-1)[None, :, :, None, :]
    frames = []
    for _ in range(N_DISTINCT_FRAMES):
        weights = rng.uniform(-1, 1, size=(3, 1, 1, 3, 3))
        base = rng.uniform(60, 190, size=(3, 1, 1, 3))
        rgb = np.clip(base + 60 * (planes * weights).sum(-1), 0, 255).astype(np.uint8)
        frames.append(camera_images.encode_frame(rgb))
    return frames


def recording(frames: list[list[bytes]], steps: int, start: int) -> Any:
    from trifinger_cluster.datasets.records import CameraRecording

    n_frames = -(-steps // STEPS_PER_FRAME)
    images = [im for f in range(n_frames) for im in frames[(start + f) % len(frames)]]
    return CameraRecording(images, (np.arange(steps) // STEPS_PER_FRAME) * 3)


def generate(logs: Path, jobs: int, episodes: int, steps: int, images: bool) -> None:
    from trifinger_cluster.datasets.episode_log import EpisodeLogWriter
    from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord, Goal
    from trifinger_cluster.policy_interface.tasks import LIFT, PUSH

    logs.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    t = np.arange(steps)[:, None]
    task, obs_size = (LIFT, LIFT_OBS_SIZE) if images else (PUSH, OBS_SIZE)
    frames = encoded_frames(rng) if images else []
    for job in range(jobs):
        path = logs / f"job{job:04d}.hdf5"
        if path.exists():
            continue
        with EpisodeLogWriter(path, task, robot_id=job % 6, obs_size=obs_size) as writer:
            for index in range(episodes):
                phase = rng.uniform(0, 6.3, obs_size)
                obs = 0.1 * np.sin(0.01 * t + phase) + rng.normal(0, 0.001, (steps, obs_size))
                actions = 0.3 * np.sin(0.02 * t + phase[:9]) + rng.normal(0, 0.01, (steps, 9))
                t_obs = np.arange(steps, dtype=np.int64) * 20
                writer.write_episode(
                    EpisodeRecord(
                        episode_index=index,
                        robot_id=job % 6,
                        goal=Goal(rng.uniform(-0.1, 0.1, 3), np.array([0, 0, 0, 1.0])),
                        observations=obs.astype(np.float32),
                        actions=actions,
                        rewards=rng.uniform(0, 1, steps),
                        achieved=rng.uniform(size=steps) > 0.8,
                        t_obs=t_obs,
                        t_action=t_obs + 10,
                        policy_latency_s=np.full(steps, 0.002),
                        late_ticks=np.zeros(steps, np.int32),
                        end=EpisodeEnd.COMPLETED,
                        message="",
                        duration_s=15.0,
                        camera_images=(recording(frames, steps, job + index) if images else None),
                    )
                )


def read_all_images(paths: list[Path]) -> tuple[int, float]:
    """The baseline: every image read from the job logs; (images, seconds)."""
    from trifinger_cluster.datasets.episode_log import LogImages, read_episodes

    started, n = time.perf_counter(), 0
    for path in paths:
        log = read_episodes(path, images=False)
        with LogImages(path) as images:
            for i in range(log.n_episodes):
                n += len(images.read(log.images_of(i)))
    return n, time.perf_counter() - started


def size_mib(path: Path) -> float:
    """Bytes on disk (blocks, as ``du``), and so the same for a sparse file."""
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_blocks * 512 for p in files) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", action="store_true", help="Lift jobs with camera images")
    parser.add_argument("--jobs", type=int, default=None, help="480; --images: 10")
    parser.add_argument("--episodes", type=int, default=None, help="8; --images: 2")
    parser.add_argument("--steps", type=int, default=None, help="750; --images: 1500")
    parser.add_argument("--logs", type=Path, default=None, help="keep the job logs here")
    parser.add_argument("--generate-only", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    defaults = (10, 2, 1500) if args.images else (480, 8, 750)
    for key, default in zip(("jobs", "episodes", "steps"), defaults, strict=True):
        if getattr(args, key) is None:
            setattr(args, key, default)
    if args.generate_only is not None:
        generate(args.generate_only, args.jobs, args.episodes, args.steps, args.images)
        return

    work = Path(tempfile.mkdtemp(prefix="trifinger-bench-merge-"))
    logs = args.logs or work / "logs"
    started = time.perf_counter()
    subprocess.run(
        [sys.executable, __file__, "--generate-only", str(logs), "--jobs", str(args.jobs),
         "--episodes", str(args.episodes), "--steps", str(args.steps),
         *(["--images"] if args.images else [])],
        check=True,
    )  # fmt: skip
    print(f"job logs: {args.jobs} in {logs}, {size_mib(logs):.0f} MiB, made in "
          f"{time.perf_counter() - started:.0f} s (child process)")  # fmt: skip

    from trifinger_cluster.datasets.merge import EpisodeSource, merge

    if args.images:
        baseline_images, baseline_s = read_all_images(sorted(logs.glob("job*.hdf5")))
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load = _common.MachineLoad()
    sources = [
        EpisodeSource(path, job_id=i, robot=f"sim-{i % 6}", commit="0" * 40)
        for i, path in enumerate(sorted(logs.glob("job*.hdf5")))
    ]
    started = time.perf_counter()
    stats = merge(sources, work / "out", "push-bench")
    wall = time.perf_counter() - started
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"merged {stats.n_jobs} jobs, {stats.n_episodes} episodes, {stats.n_transitions:,} "
        f"transitions in {wall:.1f} s: {stats.n_transitions / wall:,.0f} transitions/s"
    )
    if args.images:
        zarr_mib = size_mib(work / "out" / "push-bench.zarr")
        print(
            f"images: {baseline_images:,} merged at {baseline_images / wall:,.0f} images/s, "
            f"{zarr_mib / wall:,.0f} MiB/s of store; baseline, reading them from the job "
            f"logs alone: {baseline_images / baseline_s:,.0f} images/s"
        )
    print(
        f"outputs: push-bench.zarr {size_mib(work / 'out' / 'push-bench.zarr'):.0f} MiB, "
        f"push-bench.hdf5 {size_mib(work / 'out' / 'push-bench.hdf5'):.0f} MiB"
    )
    verdict = "met" if rss_after <= 500 else "NOT met"
    print(
        f"peak RSS of the merging process: {rss_after:.0f} MiB (before the merge, with "
        f"its imports: {rss_before:.0f} MiB); target <= 500 MiB: {verdict}"
    )
    print(load.report())
    _common.print_footer()
    if args.logs is None:
        import shutil

        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
