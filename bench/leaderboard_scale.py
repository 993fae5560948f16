"""Leaderboard at scale: 20 algorithms x 5 seeds x 6 robots x 8 episodes (4,800 trials'
episodes, 600 jobs) on one task and dataset; how long building the leaderboard takes.

The campaigns are created by the server's own service (``campaigns.create_campaign``),
dispatched by the real dispatcher, and run by simulated kinematic workers in-process:
each robot's job is claimed and reported running, then succeeded, through the server's
own services, one write transaction per API call a real worker makes (as in
``bench/dispatch_scale.py``). The results each job reports are made by the worker's own
results code (``worker/results.py``: ``aggregate`` of per-episode summaries with
their momentary-success bins) from synthetic episodes: algorithm *i* reaches the goal
with probability 0.2 + 0.03 i, so the ranking is known.

Measured: ``leaderboard()`` (the per-dataset board with its per-robot view and curves),
``task_table()`` (the paper's layout), a LaTeX export, and ``GET
/api/v1/leaderboards/push/{dataset}`` in-process through the real app (TestClient); each
``--reps`` times in fresh sessions, p50 and max.

    python bench/leaderboard_scale.py [--algorithms 20] [--seeds 5] [--robots 6] [--episodes 8]
    python bench/leaderboard_scale.py --database postgresql
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
from api_throughput import PEPPER, Backend, create_tables, make_robots, make_users

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    CampaignCreate,
    SeedSubmission,
)
from trifinger_cluster.policy_interface.protocol.names import JobStatus, TaskName
from trifinger_cluster.server import campaigns
from trifinger_cluster.server import robots as robot_service
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.leaderboard import leaderboard, task_table
from trifinger_cluster.server.leaderboard_export import ExportFormat, export
from trifinger_cluster.server.models import Campaign, Evaluation, Job, Robot, User
from trifinger_cluster.server.settings import ServerSettings
from trifinger_cluster.worker.results import CURVE_BIN_STEPS, aggregate, momentary_success_bins

DATASET = "real-expert"
EPISODE_STEPS = 750


def episode_summaries(rng: np.random.Generator, p_success: float, n: int) -> list[dict[str, Any]]:
    """What ``worker.results.episode_summary`` gives, for the fields the aggregate reads:
    the goal is reached at a random step (or never) and held from then on."""
    summaries = []
    for _ in range(n):
        achieved = np.zeros(EPISODE_STEPS, dtype=bool)
        if rng.random() < p_success:
            achieved[int(rng.integers(100, EPISODE_STEPS - 50)) :] = True
        rewards = -rng.random(EPISODE_STEPS) * 0.1 + achieved
        summaries.append(
            {
                "success": int(achieved[-1]),
                "transient_success": int(achieved.any()),
                "mean_momentary_success": float(achieved.mean()),
                "return": float(rewards.sum()),
                "max_reward": float(max(0.0, rewards.max())),
                "late_steps": 0,
                "end": "completed",
                "momentary_success_bins": momentary_success_bins(achieved),
            }
        )
    return summaries


def build(db: Database, settings: ServerSettings, args: argparse.Namespace) -> int:
    """Create the campaigns and run every trial; returns the number of jobs run."""
    users = make_users(db, args.algorithms, prefix="bench-algo")
    robot_ids = make_robots(db, args.robots)
    with db.read() as session:
        robot_id_of = dict(session.execute(select(Robot.name, Robot.id)).all())
    with db.write() as session:
        for index, user_id in enumerate(sorted(users)):
            user = session.get(User, user_id)
            assert user is not None
            campaigns.create_campaign(
                session,
                user,
                CampaignCreate(
                    name=f"algo-{index:02d}",
                    task=TaskName.PUSH,
                    dataset=DATASET,
                    algorithm=f"ALGO{index:02d}",
                    seeds=[
                        SeedSubmission(
                            repository=f"https://github.com/bench/algo-{index}", ref=f"seed{s}"
                        )
                        for s in range(args.seeds)
                    ],
                    n_episodes=args.episodes,
                ),
                settings,
            )
    algorithm_of: dict[int, int] = {}
    with db.read() as session:
        for job_id, name in session.execute(
            select(Job.id, Campaign.name)
            .join(Evaluation, Job.evaluation_id == Evaluation.id)
            .join(Campaign, Evaluation.campaign_id == Campaign.id)
        ):
            algorithm_of[job_id] = int(name.split("-")[1])
    rng = np.random.default_rng(args.seed)
    sent: list[Any] = []
    dispatcher = Dispatcher(db, settings, send=sent.append)
    done = 0
    while done < len(algorithm_of):
        for robot_id in robot_ids:
            with db.write() as session:
                robot_service.heartbeat(session, session.get(Robot, robot_id))
        sent.clear()
        dispatcher.run_once()
        if not sent:
            raise RuntimeError(f"nothing dispatched with {len(algorithm_of) - done} jobs left")
        for assignment in sent:
            p = 0.2 + 0.03 * algorithm_of[assignment.job_id]
            results = aggregate(episode_summaries(rng, p, args.episodes))
            finish(db, robot_id_of[assignment.robot_name], assignment.job_id, results, settings)
            done += 1
    return done


def finish(
    db: Database, robot_id: int, job_id: int, results: dict[str, Any], settings: ServerSettings
) -> None:
    with db.write() as session:
        robot_service.claim(session, session.get(Robot, robot_id), job_id)
    for state, report in ((JobStatus.RUNNING, None), (JobStatus.SUCCEEDED, results)):
        with db.write() as session:
            robot_service.report_state(
                session, session.get(Robot, robot_id), job_id, state, None, "0" * 40, report,
                settings,
            )  # fmt: skip


def timed(reps: int, call: Any) -> tuple[float, float, Any]:
    durations = []
    value = None
    for _ in range(reps):
        started = time.perf_counter()
        value = call()
        durations.append(time.perf_counter() - started)
    return statistics.median(durations), max(durations), value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algorithms", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--robots", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--database", choices=("sqlite", "postgresql"), default="sqlite")
    args = parser.parse_args()
    load = _common.MachineLoad()
    backend = Backend(args.database)
    try:
        url = backend.new_url("leaderboard_scale")
        create_tables(url)
        db = Database(url)
        settings = ServerSettings(
            database_url=url,
            token_pepper=PEPPER,
            max_queued_jobs_per_user=args.seeds * args.robots,
            max_running_jobs_per_user=args.robots,
        )
        started = time.perf_counter()
        n_jobs = build(db, settings, args)
        setup_s = time.perf_counter() - started
        trials = n_jobs * args.episodes
        print(f"database: {backend.describe()}")
        print(
            f"{args.algorithms} algorithms x {args.seeds} seeds x {args.robots} robots = "
            f"{n_jobs} jobs of {args.episodes} episodes = {trials} trials, set up and run "
            f"in {setup_s:.1f} s"
        )

        def board() -> Any:
            with db.read() as session:
                return leaderboard(session, TaskName.PUSH, DATASET)

        def table() -> Any:
            with db.read() as session:
                return task_table(session, TaskName.PUSH)

        from fastapi.testclient import TestClient

        from trifinger_cluster.server import auth
        from trifinger_cluster.server.app import create_app

        with db.write() as session:
            reader = auth.create_user(session, "bench-reader", auth.Role.RESEARCHER)
            token = auth.issue_user_token(session, reader, PEPPER)
        client = TestClient(create_app(settings, db))
        headers = {"Authorization": f"Bearer {token}"}

        def http_get() -> Any:
            response = client.get(f"/api/v1/leaderboards/push/{DATASET}", headers=headers)
            assert response.status_code == 200, response.text
            return response

        board()  # warm: imports, scipy, the first query plan
        results = {
            "leaderboard()": timed(args.reps, board),
            "task_table()": timed(args.reps, table),
            "LaTeX export of the board": timed(
                args.reps, lambda: export(board(), ExportFormat.LATEX)
            ),
            f"GET /api/v1/leaderboards/push/{DATASET} (in-process)": timed(args.reps, http_get),
        }
        built = results["leaderboard()"][2]
        best = built.rows[0]
        print(
            f"board: {len(built.rows)} rows, {len(built.robots)} robots; best {best.algorithm} "
            f"{best.cell.mean:.3f} ± {best.cell.std:.3f}, stars {best.cell.stars}; "
            f"curve {len(best.momentary_success)} bins of {CURVE_BIN_STEPS} steps"
        )
        for name, (p50, worst, _) in results.items():
            print(f"{name}: p50 {p50 * 1000:.1f} ms, max {worst * 1000:.1f} ms ({args.reps} reps)")
        print(load.report())
        _common.print_footer()
    finally:
        backend.close()


if __name__ == "__main__":
    main()
