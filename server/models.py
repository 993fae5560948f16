"""Database tables (SQLAlchemy 2.x). The API's schemas live apart, in ``schemas.py``."""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from trifinger_cluster.policy_interface.protocol.names import JobStatus, VideoState
from trifinger_cluster.policy_interface.protocol.names import RobotState as RobotState


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every database.

    SQLite has no time zones and hands back naive values, which then cannot be compared
    with aware ones; this stores UTC and always returns aware UTC datetimes.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use timezone-aware UTC datetimes")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    pass


class Role(enum.StrEnum):
    RESEARCHER = "researcher"
    OPERATOR = "operator"
    ADMIN = "admin"


def _enum(enum_class: type[enum.Enum], name: str) -> Enum:
    # Store the values ("queued"), not the member names, and as plain strings so that
    # adding a state needs no ALTER TYPE on PostgreSQL.
    return Enum(
        enum_class,
        name=name,
        native_enum=False,
        length=32,
        values_callable=lambda e: [m.value for m in e],
        validate_strings=True,
    )


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[Role] = mapped_column(_enum(Role, "role"))
    email: Mapped[str | None] = mapped_column(String(256))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: when the dispatcher last gave this user's job a robot (fair share)
    last_served_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class ApiToken(Base):
    """A bearer token, stored as a hash. Either a user's or a robot's."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(128), unique=True, index=True)
    #: first characters of the token, to tell tokens apart in listings
    prefix: Mapped[str] = mapped_column(String(16))
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"), index=True)
    robot_id: Mapped[int | None] = mapped_column(ForeignKey("robots.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    user: Mapped[User | None] = relationship()
    robot: Mapped[Robot | None] = relationship()


class Robot(Base):
    __tablename__ = "robots"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    #: a ``RobotBackendName`` value, as the robot registered
    backend: Mapped[str] = mapped_column(String(16), default="sim")
    state: Mapped[RobotState] = mapped_column(
        _enum(RobotState, "robot_state"), default=RobotState.OFFLINE, index=True
    )
    state_reason: Mapped[str | None] = mapped_column(Text)
    state_changed_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    state_changed_by: Mapped[str | None] = mapped_column(String(64))
    last_heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    current_job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", use_alter=True, name="fk_robot_current_job")
    )
    #: the job claimed ahead while the current one ends (``claim_ahead.py``); it runs
    #: on this robot right after the current job, or goes back to the queue
    next_job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", use_alter=True, name="fk_robot_next_job")
    )


class Campaign(Base):
    """A benchmark entry: one algorithm trained on one dataset, one evaluation per seed,
    every seed on the same robots (``campaigns.py``)."""

    __tablename__ = "campaigns"
    __table_args__ = (Index("ix_campaigns_board", "task", "dataset", "robot_set"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    task: Mapped[str] = mapped_column(String(16))
    dataset: Mapped[str] = mapped_column(String(64))
    algorithm: Mapped[str] = mapped_column(String(64))
    #: the named robot set it runs on, or ``STANDARD_ROBOT_SET``
    robot_set: Mapped[str] = mapped_column(String(64))
    #: the robots' names, fixed at creation: a trial never moves to another robot
    robots: Mapped[list[str]] = mapped_column(JSON)
    #: episodes per trial (the robot's first goals)
    n_episodes: Mapped[int] = mapped_column(Integer)
    episode_length: Mapped[int | None] = mapped_column(Integer)
    clock: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: set by cancel, cleared by resume
    cancelled_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    user: Mapped[User] = relationship()


class Collection(Base):
    """A data-collection campaign: one policy run on a set of robots until the target
    number of episodes is recorded (``data_collection.py``), then merged into a dataset."""

    __tablename__ = "collections"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    task: Mapped[str] = mapped_column(String(16))
    repository: Mapped[str] = mapped_column(Text)
    ref: Mapped[str] = mapped_column(String(256))
    #: the target in episodes; a target in hours is converted at creation
    target_episodes: Mapped[int] = mapped_column(Integer)
    #: the target as asked in hours of robot time, or None when asked in episodes
    target_hours: Mapped[float | None] = mapped_column(Float)
    #: the robots' names, fixed at creation
    robots: Mapped[list[str]] = mapped_column(JSON)
    episodes_per_job: Mapped[int] = mapped_column(Integer)
    episode_length: Mapped[int | None] = mapped_column(Integer)
    clock: Mapped[str] = mapped_column(String(16))
    #: ``ActionNoise`` fields, or None
    action_noise: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    record_images: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: when the target was reached (the last counted job ended)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    #: set by cancel: no further jobs are submitted
    cancelled_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    #: why it stopped on its own (its policy recorded nothing, job after job); final
    failure: Mapped[str | None] = mapped_column(Text)
    #: sums over its ended jobs, by use (``collection_tally.py``)
    tally_episodes_counted: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    tally_jobs_counted: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    tally_episodes_host_error: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    tally_episodes_self_test_failed: Mapped[int] = mapped_column(
        Integer, default=0, server_default="0"
    )

    user: Mapped[User] = relationship()


class DatasetBuild(Base):
    """The last merge of a collection's episodes into a dataset (``collection_dataset.py``)."""

    __tablename__ = "dataset_builds"

    collection_id: Mapped[int] = mapped_column(ForeignKey("collections.id"), primary_key=True)
    #: a ``DatasetBuildState`` value
    state: Mapped[str] = mapped_column(String(16))
    #: counts up with every build; the build's folder is named after it
    number: Mapped[int] = mapped_column(Integer)
    #: the last build that completed, the one served (also while the next one runs);
    #: ``files``, the counts and ``statistics`` are its
    ready_number: Mapped[int | None] = mapped_column(Integer)
    include_failed_self_test: Mapped[bool] = mapped_column(Boolean)
    minari: Mapped[bool] = mapped_column(Boolean)
    requested_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    #: the API process building it: a build whose process is gone may be started again
    builder: Mapped[str] = mapped_column(String(64))
    error: Mapped[str | None] = mapped_column(Text)
    n_episodes: Mapped[int] = mapped_column(Integer, default=0)
    n_transitions: Mapped[int] = mapped_column(Integer, default=0)
    #: [{"name", "size", "sha256"}] of the built files, relative to the build's folder
    files: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list)
    #: the card's statistics row (``STATISTICS``: success rate, mean return, ...)
    statistics: Mapped[dict[str, float | None]] = mapped_column(JSON, default=dict)


class RobotSet(Base):
    """An operator's named set of robots, e.g. the benchmark's hold-out robot."""

    __tablename__ = "robot_sets"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    robots: Mapped[list[str]] = mapped_column(JSON)
    description: Mapped[str] = mapped_column(Text, default="")
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class DatasetReference(Base):
    """A dataset's own mean success rate and return (the leaderboard's 'data' column),
    as an operator entered it (``dataset_references.py``)."""

    __tablename__ = "dataset_references"

    task: Mapped[str] = mapped_column(String(16), primary_key=True)
    dataset: Mapped[str] = mapped_column(String(64), primary_key=True)
    #: metric -> value
    values: Mapped[dict[str, float]] = mapped_column(JSON)
    source: Mapped[str] = mapped_column(String(128))
    note: Mapped[str] = mapped_column(Text, default="")
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Evaluation(Base):
    """One submission fanned out to K robots with the seed's fixed goals."""

    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    task: Mapped[str] = mapped_column(String(16))
    repository: Mapped[str] = mapped_column(Text)
    ref: Mapped[str] = mapped_column(String(256))
    n_robots: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: the campaign it is a seed of, and which seed (0, 1, ...)
    campaign_id: Mapped[int | None] = mapped_column(ForeignKey("campaigns.id"), index=True)
    seed: Mapped[int | None] = mapped_column(Integer)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        Index("ix_jobs_state_created", "state", "created_at"),
        Index("ix_jobs_user_state", "user_id", "state"),
        # a collection's pending jobs, and its newest ones, without reading its history
        Index("ix_jobs_collection_state", "collection_id", "state"),
        Index("ix_jobs_collection_newest", "collection_id", "id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    state: Mapped[JobStatus] = mapped_column(_enum(JobStatus, "job_status"))
    task: Mapped[str] = mapped_column(String(16))
    repository: Mapped[str] = mapped_column(Text)
    ref: Mapped[str] = mapped_column(String(256))
    commit: Mapped[str | None] = mapped_column(String(64))
    n_episodes: Mapped[int] = mapped_column(Integer)
    #: steps per episode; None is the task's
    episode_length: Mapped[int | None] = mapped_column(Integer)
    clock: Mapped[str] = mapped_column(String(16), default="realtime")
    #: the robot the user asked for, if any
    requested_robot_id: Mapped[int | None] = mapped_column(ForeignKey("robots.id"))
    #: the robot it is (or was last) assigned to
    robot_id: Mapped[int | None] = mapped_column(ForeignKey("robots.id"), index=True)
    #: robots this job already failed on with a host error (not tried again)
    excluded_robot_ids: Mapped[list[int]] = mapped_column(JSON, default=list)
    #: when the dispatcher sent it to its robot's queue (re-sent if never claimed)
    dispatched_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    evaluation_id: Mapped[int | None] = mapped_column(ForeignKey("evaluations.id"), index=True)
    #: an evaluation's job whose robot stayed out of service longer than
    #: ``evaluation_robot_wait_s``: when the dispatcher gave up waiting (the job is
    #: cancelled; the evaluation counts the robot's trial as missing)
    robot_wait_expired_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    #: 1 for the first run, 2 after a host-error retry, ...
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    host_errors: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress_episode: Mapped[int] = mapped_column(Integer, default=0)
    progress_step: Mapped[int] = mapped_column(Integer, default=0)
    progress_episode_length: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text)
    results_summary: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    queued_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    state_changed_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    wall_time_s: Mapped[float] = mapped_column(Float, default=3600.0)
    #: ``ActionNoise`` fields (std_nm, period_steps), or None
    action_noise: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    # a server default: the migration adds the column to a table that has rows
    record_images: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    #: the data-collection campaign it collects episodes for (``data_collection.py``)
    collection_id: Mapped[int | None] = mapped_column(ForeignKey("collections.id"))
    #: the ``CollectionJobUse`` its collection's sums count it with; None until it ended
    collection_use: Mapped[str | None] = mapped_column(String(32))
    #: ``VideoState``: the episode videos the robot renders after the job (``videos.py``)
    video_state: Mapped[str] = mapped_column(
        String(16), default=VideoState.OFF.value, server_default=VideoState.OFF.value
    )
    video_message: Mapped[str | None] = mapped_column(Text)

    user: Mapped[User] = relationship()
    robot: Mapped[Robot | None] = relationship(foreign_keys=[robot_id])
    requested_robot: Mapped[Robot | None] = relationship(foreign_keys=[requested_robot_id])


class JobEvent(Base):
    """State changes, progress and log lines of a job, in order (the live stream)."""

    __tablename__ = "job_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: "state", "progress", "log"
    kind: Mapped[str] = mapped_column(String(16))
    data: Mapped[dict[str, Any]] = mapped_column(JSON)


class SelfTestRecord(Base):
    __tablename__ = "self_tests"
    #: a job's post-job self-test, the newest first, without reading every robot's
    __table_args__ = (Index("ix_self_tests_job", "job_id", "id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), index=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    passed: Mapped[bool] = mapped_column(Boolean)
    summary: Mapped[str] = mapped_column(Text)
    checks: Mapped[list[dict[str, Any]]] = mapped_column(JSON)


class Artifact(Base):
    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("job_id", "attempt", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    #: artifacts of a failed attempt are kept apart from the final ones
    attempt: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(128))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class RobotEvent(Base):
    """A robot's history: state changes (from, to, reason, who), commands, host errors."""

    __tablename__ = "robot_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: "state", "command", "host_error"
    kind: Mapped[str] = mapped_column(String(16))
    #: who: "operator:olga", "self-test", "reaper", "worker", "dispatcher"
    by: Mapped[str | None] = mapped_column(String(64))
    reason: Mapped[str | None] = mapped_column(Text)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)


class RobotCommand(Base):
    """An operator's command to a robot's worker, delivered in heartbeat answers until the
    worker acknowledges it (so it runs once): ``selftest``, ``inject_fault``,
    ``clear_faults``, and a user's ``render_videos`` (``video_requests.py``)."""

    __tablename__ = "robot_commands"
    __table_args__ = (Index("ix_robot_commands_robot_open", "robot_id", "acked_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"))
    kind: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: "resume": a passing self-test for this command brings a deactivated robot back
    purpose: Mapped[str | None] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
    #: first handed to the worker in a heartbeat answer
    delivered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    acked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class Alert(Base):
    """An operator alert; one open alert per robot and kind (repeats count up)."""

    __tablename__ = "alerts"
    __table_args__ = (Index("ix_alerts_robot_kind", "robot_id", "kind"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"))
    #: "self_test_failed", "robot_offline", "host_errors"
    kind: Mapped[str] = mapped_column(String(32))
    title: Mapped[str] = mapped_column(String(256))
    message: Mapped[str] = mapped_column(Text)
    #: what failed: checks with value, threshold and bound; the job; counts
    details: Mapped[dict[str, Any]] = mapped_column(JSON)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id"))
    count: Mapped[int] = mapped_column(Integer, default=1)
    first_seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: when deliveries were last queued for it (the dedupe cooldown counts from here)
    last_notified_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    #: the condition cleared (robot back online, self-test passed); still shown until acked
    resolved_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    acknowledged_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), index=True)
    acknowledged_by: Mapped[str | None] = mapped_column(String(64))

    robot: Mapped[Robot] = relationship()
    deliveries: Mapped[list[AlertDelivery]] = relationship(
        back_populates="alert", order_by="AlertDelivery.id"
    )


class AlertDelivery(Base):
    """One sending of an alert on one channel (``email``, ``webhook``), retried with
    backoff: ``pending`` -> ``sent``, or ``retrying`` -> ... -> ``gave_up``."""

    __tablename__ = "alert_deliveries"
    __table_args__ = (Index("ix_alert_deliveries_due", "status", "next_attempt_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    alert_id: Mapped[int] = mapped_column(ForeignKey("alerts.id"), index=True)
    channel: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    last_error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    next_attempt_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: a sender holds the delivery until then (another process leaves it alone)
    claimed_until: Mapped[datetime | None] = mapped_column(UTCDateTime())
    sent_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    alert: Mapped[Alert] = relationship(back_populates="deliveries")


class ApiInstance(Base):
    """An API process saying it serves (``server/api_liveness.py``): the reaper blames a
    silent robot only for silence while some API process was there to hear it."""

    __tablename__ = "api_instances"

    #: random per process start
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: the start of its current unbroken stretch of serving (reset after a gap)
    available_since: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, index=True)
