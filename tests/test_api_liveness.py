"""The reaper blames a silent robot only for silence while an API process served
(``server/api_liveness.py``), with the real app (its lifespan beats) and the real
dispatcher round, on SQLite and PostgreSQL."""

from __future__ import annotations

from datetime import timedelta

import server_fixtures as sf
from server_fixtures import Cluster
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import api_liveness
from trifinger_cluster.server.models import ApiInstance, RobotState, utcnow


def _running_job(cluster: Cluster) -> tuple[sf.Worker, int]:
    alice = cluster.user("alice")
    robot = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, "running").status_code == 204
    return robot, job_id


def _silence_robot(cluster: Cluster, robot_id: int, seconds: float) -> None:
    """The robot's last heartbeat ``seconds`` ago, the API's own record untouched."""
    cluster.update_robot(robot_id, last_heartbeat_at=utcnow() - timedelta(seconds=seconds))


def _stop_serving(cluster: Cluster) -> None:
    """The API process stops beating, as one that died: no API serves."""
    liveness: api_liveness.ApiLiveness = cluster.client.app.state.api_liveness
    liveness.stop()


def test_the_app_records_that_it_serves(cluster: Cluster) -> None:
    with cluster.db.read() as session:
        (instance,) = session.scalars(select(ApiInstance)).all()
        assert (utcnow() - instance.last_seen_at).total_seconds() < 30
        assert api_liveness.serving_since(session, cluster.settings) is not None


def test_no_robot_is_reaped_while_no_api_serves(cluster: Cluster) -> None:
    robot, job_id = _running_job(cluster)
    _stop_serving(cluster)
    _silence_robot(cluster, robot.id, 3600)
    with cluster.db.read() as session:
        assert api_liveness.serving_since(session, cluster.settings) is None
    cluster.dispatch()
    assert cluster.robot_row(robot.id).state is RobotState.BUSY
    job = cluster.job_row(job_id)
    assert job.state is JobStatus.RUNNING and job.attempt == 1


def test_an_api_back_after_an_outage_gives_every_robot_a_full_timeout(
    cluster: Cluster,
) -> None:
    robot, job_id = _running_job(cluster)
    timeout = cluster.settings.heartbeat_timeout_s
    # silent for an hour, but the API has served only for a few seconds
    _silence_robot(cluster, robot.id, 3600)
    cluster.age_api(timeout / 2)
    cluster.dispatch()
    assert cluster.robot_row(robot.id).state is RobotState.BUSY
    assert cluster.job_row(job_id).state is JobStatus.RUNNING
    # the API has served a full timeout and the robot said nothing: it is lost
    cluster.age_api(timeout + 1)
    cluster.dispatch()
    assert cluster.robot_row(robot.id).state is RobotState.OFFLINE
    job = cluster.job_row(job_id)
    assert job.state is JobStatus.QUEUED and job.attempt == 2
    assert "stopped sending heartbeats" in (job.error or "")


def test_a_break_in_serving_starts_a_new_stretch(cluster: Cluster) -> None:
    settings = cluster.settings
    with cluster.db.write() as session:
        api_liveness.beat(session, "test-instance", settings)
    long_ago = utcnow() - timedelta(hours=1)
    with cluster.db.write() as session:
        row = session.get(ApiInstance, "test-instance")
        assert row is not None
        row.available_since = long_ago
        row.last_seen_at = utcnow()
    with cluster.db.write() as session:  # beating on: the stretch goes on
        api_liveness.beat(session, "test-instance", settings)
    with cluster.db.read() as session:
        row = session.get(ApiInstance, "test-instance")
        assert row is not None and row.available_since == long_ago
    with cluster.db.write() as session:  # silent longer than a break
        row = session.get(ApiInstance, "test-instance")
        assert row is not None
        row.last_seen_at = utcnow() - timedelta(seconds=api_liveness.break_after_s(settings) + 1)
    with cluster.db.write() as session:
        api_liveness.beat(session, "test-instance", settings)
    with cluster.db.read() as session:
        row = session.get(ApiInstance, "test-instance")
        assert row is not None
        assert (utcnow() - row.available_since).total_seconds() < 30
