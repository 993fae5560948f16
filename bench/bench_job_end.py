"""What a job's end costs: the time from the end of its last episode to ``succeeded``.

A live cluster with real parts only (``tests/live_cluster.py``): a real ``redis-server``,
the server app under uvicorn and the dispatcher (threads of this process, SQLite), one
real ``trifinger-worker serve`` process on the simulated robot. N jobs run one after the
other, each one episode of a short length on the fast clock, of a policy that really
pushes the cube (``tests/policies.py`` ``scripted_push_repo``).

Both instants come from the job's events in the database (``JobEvent.created_at``, set by
the server when it stores the event): the progress event of the last episode that carries
its summary, and the state event ``"to": "succeeded"``. What lies between: the worker
moves the cube back, runs the self-test, resets the cube, writes the report, then sends
the artifacts, the self-test and the final state (issue 10: keeping the final report
durably first, and the server writing each artifact with fsync + rename). The script
also prints the split at the ``self_test`` state event and at the first and last artifact
rows, and the time from the worker's ``event=job_ran`` log line (the job's own work
done, nothing of its end sent yet) to ``succeeded``: the part the durable writes are in.

It uses only what ``tests/live_cluster.py``, ``tests/policies.py`` and
``server/models.py`` had before issue 10 (a829637) as well, so it runs unchanged on both
trees (copy it into the other tree's ``bench/`` and run it with that tree's venv).

    python bench/bench_job_end.py [--jobs 8] [--episode-length 300] [--warmup 1]
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import shutil
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
import _common  # noqa: E402
from live_cluster import RedisServer, start_cluster, wait_for  # noqa: E402
from policies import cube_travel_m, scripted_push_repo  # noqa: E402
from sqlalchemy import select  # noqa: E402

from trifinger_cluster.server.models import Artifact, JobEvent  # noqa: E402
from trifinger_cluster.worker.job import EPISODES_FILE  # noqa: E402

ROBOT = "sim-bench-end-1"


def filesystem_of(path: Path) -> str:
    """``TYPE on MOUNTPOINT (SOURCE)`` of the filesystem holding ``path``: fsync is free
    on a tmpfs, so say where the files went."""
    best = ("?", "?", "?")
    resolved = str(path.resolve())
    for line in Path("/proc/self/mounts").read_text().splitlines():
        source, mount, fstype = line.split()[:3]
        inside = resolved == mount or resolved.startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best[1]):
            best = (fstype, mount, source)
    return f"{best[0]} on {best[1]} ({best[2]})"


def cpu_with_children_s(pid: int) -> float:
    """utime + stime of a live process and of its waited-for children (the worker waits
    for its policy process, its builds and its git, each for its own children)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default)."""
    ordered = sorted(values)
    if len(ordered) == 1:
        return ordered[0]
    position = (len(ordered) - 1) * q / 100.0
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def job_end_times(cluster: Any, job_id: int, n_episodes: int) -> dict[str, Any]:
    """The instants of the job's end, from its rows in the database."""
    with cluster.db.read() as session:
        events = session.execute(
            select(JobEvent.id, JobEvent.kind, JobEvent.created_at, JobEvent.data)
            .where(JobEvent.job_id == job_id)
            .order_by(JobEvent.id)
        ).all()
        artifacts = session.execute(
            select(Artifact.name, Artifact.size, Artifact.created_at).where(
                Artifact.job_id == job_id
            )
        ).all()
    summaries = [
        (at, data)
        for _, kind, at, data in events
        if kind == "progress" and isinstance(data, dict) and data.get("summary")
    ]
    states = [(at, data.get("to")) for _, kind, at, data in events if kind == "state"]
    assert summaries, f"job {job_id}: no progress event with an episode summary"
    last_episode_at, last = summaries[-1]
    assert int(last["episode"]) == n_episodes, (last["episode"], n_episodes)
    succeeded = [at for at, to in states if to == "succeeded"]
    assert len(succeeded) == 1, states
    self_test = [at for at, to in states if to == "self_test"]
    return {
        "last_episode_at": last_episode_at,
        "succeeded_at": succeeded[0],
        "self_test_at": self_test[-1] if self_test else None,
        "first_artifact_at": min((a[2] for a in artifacts), default=None),
        "last_artifact_at": max((a[2] for a in artifacts), default=None),
        "artifacts": len(artifacts),
        "artifact_bytes": sum(a[1] for a in artifacts),
        "summary": last["summary"],
        "states": [to for _, to in states],
    }


def cube_travel_mm(cluster: Any, job_id: int, folder: Path) -> float:
    """How far the cube got in the job's (only) episode, from its episode log."""
    response = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/{EPISODES_FILE}")
    assert response.status_code == 200, response.text
    path = folder / f"episodes-{job_id}.hdf5"
    path.write_bytes(response.content)
    try:
        return cube_travel_m(path)[0] * 1000
    finally:
        path.unlink()


def job_ran_at(cluster: Any, job_id: int) -> datetime | None:
    """When the worker logged ``event=job_ran`` (the job's own work done, its reports not
    yet sent): Celery's log time, local, millisecond resolution."""
    pattern = re.compile(
        r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}): [^\]]*\] "
        rf"event=job_ran job={job_id} ",
        re.MULTILINE,
    )
    found = pattern.findall(cluster.worker_log_text(ROBOT))
    if not found:
        return None
    stamp, millis = found[-1]
    local = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S").replace(microsecond=int(millis) * 1000)
    return local.astimezone(UTC)


def job_visible(cluster: Any, job_id: int) -> bool:
    return bool(cluster.user.get(f"/api/v1/jobs/{job_id}").status_code == 200)


def seconds(later: datetime | None, earlier: datetime | None) -> float:
    if later is None or earlier is None:
        return float("nan")
    return (later - earlier).total_seconds()


def describe(name: str, values: list[float]) -> str:
    return (
        f"{name}: median {statistics.median(values) * 1000:.1f} ms, p90 "
        f"{percentile(values, 90) * 1000:.1f} ms, max {max(values) * 1000:.1f} ms, min "
        f"{min(values) * 1000:.1f} ms (n={len(values)})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=8, help="measured jobs (sequential)")
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=1, help="jobs run first, not counted")
    parser.add_argument("--keep", action="store_true", help="keep the cluster's folder")
    args = parser.parse_args()

    import trifinger_cluster.server.models as models

    print(f"code: {Path(str(models.__file__)).resolve().parent.parent}")
    print(f"python: {sys.executable}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    folder = Path(tempfile.mkdtemp(prefix="bench-job-end-"))
    print(f"cluster folder: {folder} ({filesystem_of(folder)})")
    load = _common.MachineLoad()
    rows: list[dict[str, Any]] = []
    worker_hwm = float("nan")
    worker_cpu = 0.0
    try:
        repo = scripted_push_repo(folder / "repo")
        with (
            RedisServer(folder / "redis") as redis,
            start_cluster(
                folder / "cluster",
                redis.url,
                robots=[ROBOT],
                users=["alice"],
                worker_env={"TRIFINGER_WORKER_ROBOT_BACKEND": "sim"},
            ) as cluster,
        ):
            worker = cluster.workers[ROBOT]
            assert redis.process is not None
            tracked = [worker.pid, redis.process.pid]
            load.start()
            cpu0 = sum(cpu_with_children_s(pid) for pid in tracked)
            for index in range(args.warmup + args.jobs):
                counted = index >= args.warmup
                started = time.perf_counter()
                job_id = cluster.submit(
                    f"file://{repo}", n_episodes=1, episode_length=args.episode_length
                )
                # before HEAD's e6bb7cb the server committed a new job only after its
                # 202 was sent: the first GET could still answer 404
                wait_for(
                    functools.partial(job_visible, cluster, job_id),
                    10,
                    f"job {job_id} to be visible",
                    0.05,
                )
                job = cluster.wait_state(job_id, {"succeeded"}, timeout=300)
                wall = time.perf_counter() - started
                found = job_end_times(cluster, job_id, 1)
                end_s = seconds(found["succeeded_at"], found["last_episode_at"])
                row = {
                    "job": job_id,
                    "end_s": end_s,
                    "to_self_test_s": seconds(found["self_test_at"], found["last_episode_at"]),
                    "self_test_to_first_artifact_s": seconds(
                        found["first_artifact_at"], found["self_test_at"]
                    ),
                    "first_to_last_artifact_s": seconds(
                        found["last_artifact_at"], found["first_artifact_at"]
                    ),
                    "last_artifact_to_succeeded_s": seconds(
                        found["succeeded_at"], found["last_artifact_at"]
                    ),
                    "job_ran_to_succeeded_s": seconds(
                        found["succeeded_at"], job_ran_at(cluster, job_id)
                    ),
                    "wall_s": wall,
                }
                summary = found["summary"]
                moved_mm = cube_travel_mm(cluster, job_id, folder)
                assert job["results"] is not None, job
                print(
                    f"{'job' if counted else 'warm-up job'} {job_id}: last episode -> "
                    f"succeeded {end_s * 1000:.1f} ms (-> self_test "
                    f"{row['to_self_test_s'] * 1000:.1f}, -> first artifact "
                    f"{row['self_test_to_first_artifact_s'] * 1000:.1f}, -> last artifact "
                    f"{row['first_to_last_artifact_s'] * 1000:.1f}, -> succeeded "
                    f"{row['last_artifact_to_succeeded_s'] * 1000:.1f}; worker log job_ran -> "
                    f"succeeded {row['job_ran_to_succeeded_s'] * 1000:.0f}); "
                    f"{found['artifacts']} artifacts, {found['artifact_bytes'] / 1024:.0f} KiB; "
                    f"episode end={summary.get('end')} success={summary.get('success')} "
                    f"n_steps={summary.get('n_steps')}; cube moved {moved_mm:.0f} mm; "
                    f"submit -> succeeded {wall:.2f} s; states {found['states']}",
                    flush=True,
                )
                if counted:
                    rows.append(row)
            # read before the worker stops (start_cluster's exit stops it)
            worker_hwm = _common.proc_peak_rss_mib(worker.pid)
            worker_cpu = sum(cpu_with_children_s(pid) for pid in tracked) - cpu0
    finally:
        if args.keep:
            print(f"kept: {folder}")
        else:
            shutil.rmtree(folder, ignore_errors=True)

    print()
    print(
        f"jobs: {len(rows)} measured (+{args.warmup} warm-up), sequential, 1 episode of "
        f"{args.episode_length} steps each, fast clock, simulated robot, SQLite"
    )
    print(describe("last episode -> succeeded", [r["end_s"] for r in rows]))
    print(describe("  last episode -> self_test state", [r["to_self_test_s"] for r in rows]))
    print(
        describe(
            "  self_test state -> first artifact row (self-test, cube reset, report)",
            [r["self_test_to_first_artifact_s"] for r in rows],
        )
    )
    print(
        describe(
            "  first -> last artifact row (uploads)", [r["first_to_last_artifact_s"] for r in rows]
        )
    )
    print(
        describe(
            "  last artifact row -> succeeded (self-test report, final state)",
            [r["last_artifact_to_succeeded_s"] for r in rows],
        )
    )
    print(
        describe(
            "worker log event=job_ran -> succeeded (final report, uploads, self-test report,"
            " final state)",
            [r["job_ran_to_succeeded_s"] for r in rows],
        )
    )
    print(describe("submit -> succeeded (wall, this process)", [r["wall_s"] for r in rows]))
    print(f"worker peak RSS: {worker_hwm:.1f} MiB (VmHWM of pid, read before it stopped)")
    print(f"worker (with its children) + redis-server CPU: {worker_cpu:.1f} CPU-s")
    print(load.report(worker_cpu))
    _common.print_footer()


if __name__ == "__main__":
    main()
