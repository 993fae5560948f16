"""The operator-facing HTTP API: the fleet, robot actions, robot history, alerts.

Operators and admins only (a researcher's token gets 403). The server answers with these
classes and the operator CLI (``trifinger-cluster``) parses the answers with the very
same ones. Answers accept fields a newer server adds (pydantic's default
``extra="ignore"``); requests refuse unknown fields (``extra="forbid"``), so that a typo
is a 422, not a silently dropped value.

::

    GET  /operators/robots                   FleetPublic
    POST /robots/{name}/drain                RobotAction -> RobotActionDone
    POST /robots/{name}/resume               RobotActionDone
    POST /robots/{name}/deactivate           RobotAction -> RobotActionDone
    POST /robots/{name}/selftest             RobotActionDone
    POST /robots/{name}/inject-fault         FaultRequest -> RobotActionDone
    GET  /robots/{name}/self-tests           SelfTestsPublic
    GET  /robots/{name}/events               RobotEventsPublic
    GET  /robots/{name}/commands             CommandsPublic
    GET  /alerts?open=true                   AlertsPublic
    POST /alerts/{id}/ack                    AlertPublic
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from .names import JobStatus, RobotState
from .robot_api import StoredText


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


# -- requests (operator -> server) ----------------------------------------------------


class RobotAction(_Request):
    """The body of a drain or a deactivation (optional): why, for the robot's history."""

    reason: StoredText | None = Field(default=None, max_length=2000)


class FaultRequest(_Request):
    """``POST /robots/{name}/inject-fault`` (simulated robots only): a fault, or clear."""

    fault: StoredText | None = Field(default=None, max_length=64, examples=["stuck_joint:4"])
    clear: bool = False


# -- a robot's history ------------------------------------------------------------------


class SelfTestPublic(_Answer):
    """One self-test, with every check's value and threshold."""

    id: int
    #: the job it followed; None for one an operator asked for
    job_id: int | None
    created_at: datetime
    passed: bool
    summary: str
    checks: list[dict[str, Any]]


class SelfTestsPublic(_Answer):
    robot: str
    #: newest first
    data: list[SelfTestPublic]
    count: int


class CommandPublic(_Answer):
    """A command queued for a robot's worker (self-test, fault), and what became of it."""

    id: int
    kind: str
    payload: dict[str, Any]
    #: why it was queued (``resume``: the self-test that brings a robot back)
    purpose: str | None
    created_at: datetime
    created_by: str
    delivered_at: datetime | None
    acked_at: datetime | None
    result: dict[str, Any] | None


class CommandsPublic(_Answer):
    #: newest first
    data: list[CommandPublic]
    count: int


class RobotEventPublic(_Answer):
    """A state change, a command or a host error in a robot's history."""

    id: int
    kind: str
    created_at: datetime
    by: str | None
    reason: str | None
    data: dict[str, Any]


class RobotEventsPublic(_Answer):
    #: newest first
    data: list[RobotEventPublic]
    count: int


# -- the fleet --------------------------------------------------------------------------


class CurrentJob(_Answer):
    """The job a robot is working on, and how far it is."""

    id: int
    state: JobStatus
    user: str
    episode: int
    n_episodes: int
    step: int
    episode_length: int


class FleetRobot(_Answer):
    name: str
    backend: str
    state: RobotState
    state_reason: str | None
    state_changed_at: datetime
    state_changed_by: str | None
    last_heartbeat_at: datetime | None
    current_job: CurrentJob | None
    last_self_test: SelfTestPublic | None
    #: commands the worker has not acknowledged yet, oldest first
    pending_commands: list[CommandPublic]
    #: alerts about this robot no operator has acknowledged
    open_alerts: int


class FleetPublic(_Answer):
    #: by robot name
    data: list[FleetRobot]
    count: int


class RobotActionDone(_Answer):
    robot: str
    #: the robot's state after the action
    state: RobotState
    #: the command queued for the worker (resume of a deactivated robot: its self-test)
    command_id: int | None
    message: str


# -- alerts -----------------------------------------------------------------------------


class DeliveryPublic(_Answer):
    """An alert's delivery on one channel (mail, webhook)."""

    channel: str
    status: str
    attempts: int
    last_error: str | None
    next_attempt_at: datetime
    sent_at: datetime | None


class AlertPublic(_Answer):
    id: int
    robot: str
    kind: str
    title: str
    message: str
    details: dict[str, Any]
    job_id: int | None
    #: how often it was raised again while open
    count: int
    first_seen_at: datetime
    last_seen_at: datetime
    resolved_at: datetime | None
    acknowledged_at: datetime | None
    acknowledged_by: str | None
    deliveries: list[DeliveryPublic]


class AlertsPublic(_Answer):
    data: list[AlertPublic]
    count: int
