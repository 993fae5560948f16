"""Prometheus metrics, computed from the database at scrape time (``GET /metrics``).

They name users (the queue per user) and robots, so only the scraper reads them: a
request must carry the server's ``metrics_token`` as its bearer token (Prometheus's
``authorization: {credentials: ...}``), and without a token set ``/metrics`` is closed.

A custom collector reads the database on every scrape, so every API process answers the
same numbers and nothing is lost on a restart. What comes from where:

==========================================  ==============================================
``trifinger_jobs{state}``                   jobs by state (all time)
``trifinger_queue_length{user}``            queued jobs per user
``trifinger_robots{state}``                 robots per state
``trifinger_robot_state{robot,state}``      1 for each robot's current state
``trifinger_job_duration_seconds{task,      claim (``started_at``) to ``finished_at`` of
state}``                                    jobs finished within ``metrics_window_s``
``trifinger_job_stage_duration_seconds      time between consecutive state events of
{stage}``                                   those jobs: queued (wait), preparing (fetch
                                            and build), running, self_test
``trifinger_policy_latency_seconds          each episode's p50 and p99 policy latency from
{percentile}``                              the episode summaries the worker reports (a
                                            histogram of per-episode percentiles: per-step
                                            latencies stay in the job's HDF5 log)
``trifinger_late_steps_total{robot}``       sum of results.json's aggregate ``late_steps``
                                            over the jobs of each robot
``trifinger_self_test_failures_total        failed self-tests per robot (all time)
{robot}``
``trifinger_self_tests_total{robot}``       all self-tests per robot
``trifinger_alerts_open{kind}``             unacknowledged alerts
==========================================  ==============================================
"""

from __future__ import annotations

import bisect
import hmac
from collections import defaultdict
from collections.abc import Iterable, Iterator, Sequence
from datetime import timedelta

from fastapi.responses import PlainTextResponse, Response
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector, CollectorRegistry
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.names import JobStatus

from .db import Database
from .job_states import FINAL_STATES
from .models import Alert, Job, JobEvent, Robot, RobotState, SelfTestRecord, User, utcnow
from .settings import ServerSettings


def scrape_refusal(token: str, authorization: str | None) -> Response | None:
    """The answer to a scrape without the right token (None: it has it)."""
    if not token:
        return PlainTextResponse(
            "/metrics is closed: set TRIFINGER_METRICS_TOKEN on the server and scrape with "
            "it as the bearer token",
            status_code=403,
        )
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.encode(), token.encode()):
        return PlainTextResponse(
            "/metrics needs the scrape token (TRIFINGER_METRICS_TOKEN) as its bearer token",
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )
    return None


#: seconds: a job takes minutes (a Push episode is 15 s, 8 of them plus build and checks)
DURATION_BUCKETS = (1, 5, 15, 30, 60, 120, 300, 600, 1200, 1800, 3600, 7200)
#: seconds: the budget is 10 ms (Push) and 2 ms (Lift); expert policies take < 1 ms
LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 1.0)
STAGES = ("queued", "preparing", "running", "self_test")


def histogram(
    name: str,
    documentation: str,
    labels: Sequence[str],
    samples: dict[tuple[str, ...], list[float]],
    buckets: Sequence[float],
) -> HistogramMetricFamily:
    """A histogram family from raw observations per label set."""
    family = HistogramMetricFamily(name, documentation, labels=list(labels))
    for label_values, values in sorted(samples.items()):
        ordered = sorted(values)
        cumulative = [(str(float(b)), float(bisect.bisect_right(ordered, b))) for b in buckets]
        cumulative.append(("+Inf", float(len(ordered))))
        family.add_metric(list(label_values), cumulative, sum_value=float(sum(ordered)))
    return family


class DatabaseCollector(Collector):
    def __init__(self, db: Database, settings: ServerSettings) -> None:
        self.db = db
        self.settings = settings

    def collect(self) -> Iterator[Metric]:
        with self.db.read() as session:
            jobs = GaugeMetricFamily("trifinger_jobs", "Jobs by state.", labels=["state"])
            counts: dict[JobStatus, int] = {
                state: count
                for state, count in session.execute(
                    select(Job.state, func.count()).group_by(Job.state)
                )
            }
            for state in JobStatus:
                jobs.add_metric([state.value], float(counts.get(state, 0)))
            yield jobs

            queue = GaugeMetricFamily(
                "trifinger_queue_length", "Queued jobs per user.", labels=["user"]
            )
            for user, count in session.execute(
                select(User.name, func.count())
                .join(Job, Job.user_id == User.id)
                .where(Job.state == JobStatus.QUEUED)
                .group_by(User.name)
                .order_by(User.name)
            ):
                queue.add_metric([user], float(count))
            yield queue

            robots = session.execute(select(Robot.name, Robot.state).order_by(Robot.name)).all()
            per_state = GaugeMetricFamily("trifinger_robots", "Robots by state.", labels=["state"])
            each = GaugeMetricFamily(
                "trifinger_robot_state",
                "1 for the state each robot is in, 0 for the others.",
                labels=["robot", "state"],
            )
            for state in RobotState:
                per_state.add_metric([state.value], float(sum(1 for _, s in robots if s is state)))
            for name, current in robots:
                for state in RobotState:
                    each.add_metric([name, state.value], 1.0 if current is state else 0.0)
            yield per_state
            yield each

            yield from self._job_histograms(session)

            late = CounterMetricFamily(
                "trifinger_late_steps",
                "Policy steps whose action came late (results.json aggregate late_steps).",
                labels=["robot"],
            )
            late_by_robot: dict[str, float] = defaultdict(float)
            for robot, summary in session.execute(
                select(Robot.name, Job.results_summary)
                .join(Robot, Job.robot_id == Robot.id)
                .where(Job.results_summary.is_not(None))
            ):
                value = summary.get("late_steps") if isinstance(summary, dict) else None
                if isinstance(value, int | float):
                    late_by_robot[robot] += float(value)
            for robot, total in sorted(late_by_robot.items()):
                late.add_metric([robot], total)
            yield late

            failures = CounterMetricFamily(
                "trifinger_self_test_failures", "Failed self-tests per robot.", labels=["robot"]
            )
            tests = CounterMetricFamily(
                "trifinger_self_tests", "Self-tests per robot.", labels=["robot"]
            )
            for name, total, failed in session.execute(
                select(
                    Robot.name,
                    func.count(SelfTestRecord.id),
                    func.count(SelfTestRecord.id).filter(SelfTestRecord.passed.is_(False)),
                )
                .join(SelfTestRecord, SelfTestRecord.robot_id == Robot.id, isouter=True)
                .group_by(Robot.name)
                .order_by(Robot.name)
            ):
                failures.add_metric([name], float(failed))
                tests.add_metric([name], float(total))
            yield failures
            yield tests

            open_alerts = GaugeMetricFamily(
                "trifinger_alerts_open", "Unacknowledged alerts by kind.", labels=["kind"]
            )
            for kind, count in session.execute(
                select(Alert.kind, func.count())
                .where(Alert.acknowledged_at.is_(None))
                .group_by(Alert.kind)
                .order_by(Alert.kind)
            ):
                open_alerts.add_metric([kind], float(count))
            yield open_alerts

    def _job_histograms(self, session: Session) -> Iterable[Metric]:
        since = utcnow() - timedelta(seconds=self.settings.metrics_window_s)
        finished = session.execute(
            select(Job.id, Job.task, Job.state, Job.started_at, Job.finished_at).where(
                Job.finished_at.is_not(None),
                Job.finished_at >= since,
                Job.state.in_(list(FINAL_STATES)),
            )
        ).all()
        durations: dict[tuple[str, ...], list[float]] = defaultdict(list)
        for _, task, state, started, ended in finished:
            if started is not None and ended is not None:
                durations[(task, state.value)].append((ended - started).total_seconds())
        yield histogram(
            "trifinger_job_duration_seconds",
            "Jobs from claim to their final state (finished within the metrics window).",
            ["task", "state"],
            durations,
            DURATION_BUCKETS,
        )
        ids = [row[0] for row in finished]
        stages: dict[tuple[str, ...], list[float]] = {(s,): [] for s in STAGES}
        latencies: dict[tuple[str, ...], list[float]] = {("p50",): [], ("p99",): []}
        for start in range(0, len(ids), 500):
            chunk = ids[start : start + 500]
            events = session.execute(
                select(JobEvent.job_id, JobEvent.kind, JobEvent.created_at, JobEvent.data)
                .where(JobEvent.job_id.in_(chunk), JobEvent.kind.in_(["state", "progress"]))
                .order_by(JobEvent.job_id, JobEvent.id)
            ).all()
            previous: tuple[int, str, float] | None = None
            for job_id, kind, at, data in events:
                if kind == "progress":
                    summary = data.get("summary") if isinstance(data, dict) else None
                    if isinstance(summary, dict):
                        for quantile in ("p50", "p99"):
                            value = summary.get(f"policy_latency_{quantile}_ms")
                            if isinstance(value, int | float):
                                latencies[(quantile,)].append(float(value) / 1000.0)
                    continue
                moment = at.timestamp()
                if previous is not None and previous[0] == job_id and previous[1] in STAGES:
                    stages[(previous[1],)].append(moment - previous[2])
                previous = (job_id, str(data.get("to", "")), moment)
        yield histogram(
            "trifinger_job_stage_duration_seconds",
            "Time jobs spent in each state (finished jobs within the metrics window).",
            ["stage"],
            stages,
            DURATION_BUCKETS,
        )
        yield histogram(
            "trifinger_policy_latency_seconds",
            "Per-episode p50 and p99 policy latency (episode summaries of finished jobs).",
            ["percentile"],
            latencies,
            LATENCY_BUCKETS,
        )


def registry(db: Database, settings: ServerSettings) -> CollectorRegistry:
    """A registry of only this service's metrics, read from ``db`` at each scrape."""
    found = CollectorRegistry(auto_describe=False)
    found.register(DatabaseCollector(db, settings))
    return found
