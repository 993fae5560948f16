"""The API's schemas, kept apart from the ORM models.

The models of both HTTP APIs are the contract's (``policy_interface/protocol``), which
the researcher's client and the robot workers parse their answers with; they are
re-exported here under their names, so that the routes and services import every
schema from one place.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from trifinger_cluster.policy_interface.protocol.errors_api import (
    ErrorMessage,
    FieldError,
    InvalidRequest,
)
from trifinger_cluster.policy_interface.protocol.researcher_api import (
    ArtifactPublic,
    ArtifactsPublic,
    AttemptPublic,
    EvaluationCreate,
    EvaluationPublic,
    EvaluationState,
    EventPublic,
    JobCreate,
    JobPublic,
    JobsPublic,
    JobSubmitted,
    JobTimeline,
    MetricSummary,
    Progress,
    RobotPublic,
    RobotsPublic,
    TrialPublic,
    TrialStatus,
)
from trifinger_cluster.policy_interface.protocol.robot_api import (
    MAX_INT,
    ArtifactStored,
    CommandAck,
    HeartbeatAnswer,
    JobClaimed,
    LogReport,
    ProgressReport,
    ReportText,
    RobotRegister,
    SelfTestReportIn,
    StateReport,
    StoredText,
    VideoReport,
)

__all__ = [
    "MAX_INT",
    "ArtifactPublic",
    "ArtifactStored",
    "ArtifactsPublic",
    "AttemptPublic",
    "CommandAck",
    "DashboardCaller",
    "DashboardScope",
    "ErrorMessage",
    "EvaluationCreate",
    "EvaluationPublic",
    "EvaluationState",
    "EventPublic",
    "FieldError",
    "HeartbeatAnswer",
    "InvalidRequest",
    "JobClaimed",
    "JobCreate",
    "JobPublic",
    "JobSubmitted",
    "JobTimeline",
    "JobsPublic",
    "LogReport",
    "MetricSummary",
    "Progress",
    "ProgressReport",
    "ReportText",
    "RobotPublic",
    "RobotRegister",
    "RobotsPublic",
    "SelfTestReportIn",
    "StateReport",
    "StoredText",
    "StreamTicket",
    "TrialPublic",
    "TrialStatus",
    "VideoReport",
]


# -- the dashboard's own answers (the pages read them; no client parses them) -----------

#: What a dashboard stream shows: ``fleet`` (operators) or the caller's ``own`` jobs.
DashboardScope = Literal["fleet", "own"]


class DashboardCaller(BaseModel):
    """Who a dashboard token belongs to."""

    name: str
    role: str
    operator: bool


class StreamTicket(BaseModel):
    """A short-lived ticket for the dashboard's event stream (an EventSource cannot send
    an Authorization header)."""

    ticket: str
    scope: DashboardScope
    expires_in: int
    #: the stream's URL with the ticket in it, ready for ``new EventSource(url)``
    url: str
