"""Episode videos from a job's log: render + encode time and size per Push episode.

The log is a real one: a Push job of the bundled scripted policy (``examples/
scripted_push``) on the simulator, fast clock, written in a child process (so that the
job's memory is not counted). The renderer (``worker/episode_video.py``) then writes
one MP4 per episode in this process, as a renderer process would.

Figures per episode: wall seconds and CPU seconds (this process: the stable figure on a
shared machine), MB of MP4, frames; beside, in the same run, the baseline: PyBullet's
TinyRenderer alone drawing the same frames (the three cameras, posed at the same
states, no overlay, no encoding), so the renderer's own cost is the difference. Then
the peak RSS of this process, the other processes' CPU meanwhile, and the command.

    python bench/episode_video.py [--episodes 1] [--steps 750] [--fps 10] [--log PATH]
        [--keep DIR]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

SCRIPTED_PUSH_DIR = _common.REPO / "examples" / "scripted_push"
SCRIPTED_PUSH_CLASS = "scripted_push_example.policies.ScriptedPushPolicy"
#: the bounds this benchmark checks, per 750-step Push episode at 10 fps
RENDER_CPU_S_BOUND = 60.0
SIZE_MB_BOUND = 5.0


def write_log(out: Path, episodes: int, steps: int) -> None:
    """A real Push job of the scripted policy on the simulator (runs in a child)."""
    from trifinger_cluster.policy_interface.protocol.names import JobStatus
    from trifinger_cluster.policy_interface.tasks import PUSH
    from trifinger_cluster.worker.control_loop import ClockMode
    from trifinger_cluster.worker.job import JobRunner, JobSpec, PolicyLaunch

    spec = JobSpec(
        task=PUSH,
        robot_id=1,
        policy_class=SCRIPTED_PUSH_CLASS,
        n_episodes=episodes,
        clock=ClockMode.FAST,
        charge_policy_time=False,
        episode_length=steps,
        post_job_checks=False,
    )
    outcome = JobRunner(spec, out, launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR])).run()
    if outcome.status is not JobStatus.SUCCEEDED:
        raise SystemExit(f"the job that writes the log failed: {outcome.message}")


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def floor_render(log_path: Path, fps: float, tile_size: int) -> tuple[int, float, float]:
    """The baseline: the cameras alone drawing every frame's state; (frames, wall, CPU)."""
    from trifinger_cluster.datasets.episode_log import read_episodes
    from trifinger_cluster.worker.episode_video import ArenaScene, episode_states, frame_steps

    log = read_episodes(log_path, images=False)
    frames = 0
    with ArenaScene(tile_size) as scene:
        wall0, cpu0 = time.perf_counter(), cpu_s()
        for i in range(log.n_episodes):
            states = episode_states(log, i)
            for step in frame_steps(states.n_steps, fps):
                scene.pose(
                    states.joint_positions[step],
                    states.cube_positions[step],
                    states.cube_orientations[step],
                )
                scene.render()
                frames += 1
        return frames, time.perf_counter() - wall0, cpu_s() - cpu0


class CpuSplit:
    """CPU seconds spent inside the scene's rendering and inside the encoder, measured by
    wrapping the two methods during the full render (the rest is the overlay and the
    reading of the log)."""

    def __init__(self) -> None:
        from trifinger_cluster.worker.episode_video import ArenaScene
        from trifinger_cluster.worker.video_encode import Mp4Writer

        self.render_s = 0.0
        self.encode_s = 0.0
        self._restore = [(ArenaScene, "render"), (Mp4Writer, "write")]
        self._originals = [getattr(cls, name) for cls, name in self._restore]
        ArenaScene.render = self._timed(ArenaScene.render, "render_s")  # type: ignore[method-assign]
        Mp4Writer.write = self._timed(Mp4Writer.write, "encode_s")  # type: ignore[method-assign]

    def _timed(self, method, field):  # type: ignore[no-untyped-def]
        def timed(*args, **kwargs):  # type: ignore[no-untyped-def]
            started = cpu_s()
            try:
                return method(*args, **kwargs)
            finally:
                setattr(self, field, getattr(self, field) + cpu_s() - started)

        return timed

    def restore(self) -> None:
        for (cls, name), original in zip(self._restore, self._originals, strict=True):
            setattr(cls, name, original)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--steps", type=int, default=750, help="per episode (Push: 750)")
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--tile-size", type=int, default=270)
    parser.add_argument("--log", type=Path, default=None, help="render this log instead")
    parser.add_argument("--keep", type=Path, default=None, help="copy the videos here")
    parser.add_argument("--write-log", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.write_log is not None:
        write_log(args.write_log, args.episodes, args.steps)
        return

    work = Path(tempfile.mkdtemp(prefix="trifinger-bench-video-"))
    log_path = args.log
    if log_path is None:
        started = time.perf_counter()
        job_dir = work / "job"
        subprocess.run(
            [sys.executable, __file__, "--write-log", str(job_dir),
             "--episodes", str(args.episodes), "--steps", str(args.steps)],
            check=True,
        )  # fmt: skip
        log_path = job_dir / "episodes.hdf5"
        print(
            f"log: a real {args.episodes}-episode Push job of {args.steps} steps (scripted "
            f"policy, simulator, fast clock) in {time.perf_counter() - started:.0f} s "
            f"(child process), {log_path.stat().st_size / 1e6:.1f} MB"
        )

    from trifinger_cluster.datasets.episode_log import read_episodes
    from trifinger_cluster.worker.episode_video import frame_size, render_episode_videos

    log = read_episodes(log_path, images=False)
    n_episodes = int((log.n_steps > 0).sum())
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load = _common.MachineLoad()
    floor_frames, floor_wall, floor_cpu = floor_render(log_path, args.fps, args.tile_size)
    split = CpuSplit()
    wall0, cpu0 = time.perf_counter(), cpu_s()
    try:
        videos = render_episode_videos(log_path, work / "videos", args.fps, args.tile_size)
    finally:
        split.restore()
    wall, cpu = time.perf_counter() - wall0, cpu_s() - cpu0
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    mb = sum(p.stat().st_size for p in videos) / 1e6
    width, height = frame_size(args.tile_size)
    episode_s = float(log.n_steps.sum()) / 50 / max(n_episodes, 1)

    print(
        f"videos: {len(videos)} of {n_episodes} episodes, {floor_frames} frames of "
        f"{width}x{height} at {args.fps:g} fps (H.264, {episode_s:.1f} s of episode each)"
    )
    print(
        f"render + encode per episode: {wall / n_episodes:.1f} s wall, "
        f"{cpu / n_episodes:.1f} CPU-s ({1000 * cpu / floor_frames:.0f} CPU-ms per frame); "
        f"baseline, TinyRenderer alone on the same frames: {floor_wall / n_episodes:.1f} s "
        f"wall, {floor_cpu / n_episodes:.1f} CPU-s ({1000 * floor_cpu / floor_frames:.0f} "
        f"CPU-ms per frame)"
    )
    print(
        f"CPU of the full render: TinyRenderer {100 * split.render_s / cpu:.0f} %, encoding "
        f"{100 * split.encode_s / cpu:.0f} %, overlay and the rest "
        f"{100 * (cpu - split.render_s - split.encode_s) / cpu:.0f} %"
    )
    print(
        f"size per episode: {mb / n_episodes:.2f} MB "
        f"({8 * mb / n_episodes / episode_s * 1000:.0f} kbit/s)"
    )
    if args.steps == 750 and args.fps == 10 and args.tile_size == 270:
        per_episode = cpu / n_episodes
        print(
            f"bounds per Push episode: render <= {RENDER_CPU_S_BOUND:.0f} CPU-s: "
            f"{'met' if per_episode <= RENDER_CPU_S_BOUND else 'NOT met'}; size <= "
            f"{SIZE_MB_BOUND:.0f} MB: {'met' if mb / n_episodes <= SIZE_MB_BOUND else 'NOT met'}"
        )
    print(
        f"peak RSS of the rendering process: {rss_after:.0f} MiB (before rendering, with "
        f"the log read and the imports: {rss_before:.0f} MiB)"
    )
    print_cube_to_goal(log, args.fps)
    print(load.report())
    _common.print_footer()
    import shutil

    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        for path in videos:
            shutil.copy2(path, args.keep / path.name)
        print(f"videos kept in {args.keep}")
    shutil.rmtree(work, ignore_errors=True)


def print_cube_to_goal(log: object, fps: float) -> None:
    """What the videos show of the policy: the cube's distance to the goal on each
    video's first and last frame (the tracked pose drawn there)."""
    import numpy as np

    from trifinger_cluster.worker.episode_video import episode_states, frame_steps

    rows = []
    for i in range(log.n_episodes):  # type: ignore[attr-defined]
        states = episode_states(log, i)  # type: ignore[arg-type]
        if states.n_steps == 0:
            continue
        shown = frame_steps(states.n_steps, fps)
        first, last = (
            1000 * float(np.linalg.norm(states.cube_positions[k] - states.goal_position))
            for k in (shown[0], shown[-1])
        )
        rows.append(f"{states.episode_index}: {first:.0f} -> {last:.0f} mm")
    print("cube to goal, first -> last frame: " + ", ".join(rows))


if __name__ == "__main__":
    main()
