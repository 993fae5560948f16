"""Leaderboard routes, open to every signed-in user: the boards per task and dataset, the
paper's table per task, their exports and plots (``leaderboard.py``)."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Response

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DEFAULT_DDOF,
    STANDARD_ROBOT_SET,
    Comparison,
    LeaderboardIndexEntry,
    LeaderboardMetric,
    LeaderboardPublic,
    TaskTablePublic,
)
from trifinger_cluster.policy_interface.protocol.names import TaskName

from .. import leaderboard as service
from .. import leaderboard_plots as plots
from ..errors import refusals
from ..leaderboard_export import ExportFormat, export
from .deps import CurrentUser, SessionDep
from .inputs import LabelPath, StrictJSONRoute

router = APIRouter(
    prefix="/leaderboards",
    tags=["leaderboards"],
    route_class=StrictJSONRoute,
    responses=refusals(401),
)

#: the media type of each export
MEDIA_TYPES = {
    ExportFormat.CSV: "text/csv; charset=utf-8",
    ExportFormat.MARKDOWN: "text/markdown; charset=utf-8",
    ExportFormat.LATEX: "application/x-latex; charset=utf-8",
}
_TEXT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {media.split(";")[0]: {} for media in MEDIA_TYPES.values()}}
}
_PNG: dict[int | str, dict[str, Any]] = {200: {"content": {"image/png": {}}}}

RobotSetQuery = Annotated[
    str,
    Query(
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9._+-]*$",
        description="The robot set: the campaigns' default robots, or a named set (hold-out)",
    ),
]
MetricQuery = Annotated[LeaderboardMetric, Query()]
ComparisonQuery = Annotated[
    Comparison | None,
    Query(description="Whom the best must beat for a star; default the paper's for the task"),
]
DdofQuery = Annotated[int, Query(ge=0, le=1, description="Delta degrees of freedom of the std")]
FormatQuery = Annotated[
    ExportFormat | None, Query(alias="format", description="An export instead of JSON")
]


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("", response_model=list[LeaderboardIndexEntry], operation_id="list_leaderboards")
def list_leaderboards(session: SessionDep, user: CurrentUser) -> list[LeaderboardIndexEntry]:
    return service.leaderboard_index(session)


@dataclass
class BoardOptions:
    """The query of a board or task table: which robot set and metric, and how."""

    robot_set: RobotSetQuery = STANDARD_ROBOT_SET
    metric: MetricQuery = LeaderboardMetric.SUCCESS
    comparison: ComparisonQuery = None
    ddof: DdofQuery = DEFAULT_DDOF
    fmt: FormatQuery = None

    def answer(
        self, board: LeaderboardPublic | TaskTablePublic, name: str
    ) -> LeaderboardPublic | TaskTablePublic | Response:
        """The board as JSON, or its export in the format asked for."""
        if self.fmt is None:
            return board
        fmt = self.fmt
        suffix = {ExportFormat.CSV: "csv", ExportFormat.MARKDOWN: "md", ExportFormat.LATEX: "tex"}
        return Response(
            export(board, fmt),
            media_type=MEDIA_TYPES[fmt],
            headers={
                "Content-Disposition": (
                    f'inline; filename="{name}-{self.robot_set}-{self.metric.value}.{suffix[fmt]}"'
                )
            },
        )


BoardOptionsDep = Annotated[BoardOptions, Depends()]


@router.get(
    "/{task}",
    response_model=TaskTablePublic,
    operation_id="get_task_table",
    responses={**refusals(422), **_TEXT_RESPONSES},
)
def get_task_table(
    task: TaskName, session: SessionDep, user: CurrentUser, options: BoardOptionsDep
) -> TaskTablePublic | Response:
    table = service.task_table(
        session, task, options.robot_set, options.metric, options.comparison, options.ddof
    )
    return options.answer(table, task.value)


@router.get(
    "/{task}/plots/normalised.png",
    operation_id="get_normalised_plot",
    response_class=Response,
    responses={**refusals(422), **_PNG},
)
def get_normalised_plot(
    task: TaskName,
    session: SessionDep,
    user: CurrentUser,
    robot_set: RobotSetQuery = STANDARD_ROBOT_SET,
    metric: MetricQuery = LeaderboardMetric.SUCCESS,
) -> Response:
    return _png(plots.normalised_png(service.task_table(session, task, robot_set, metric)))


@router.get(
    "/{task}/{dataset}",
    response_model=LeaderboardPublic,
    operation_id="get_leaderboard",
    responses={**refusals(422), **_TEXT_RESPONSES},
)
def get_leaderboard(
    task: TaskName,
    dataset: LabelPath,
    session: SessionDep,
    user: CurrentUser,
    options: BoardOptionsDep,
) -> LeaderboardPublic | TaskTablePublic | Response:
    board = service.leaderboard(
        session, task, dataset, options.robot_set, options.metric, options.comparison, options.ddof
    )
    return options.answer(board, f"{task.value}-{dataset}")


class BoardPlot(enum.StrEnum):
    """The plots of a board, by the name in their URL."""

    MOMENTARY_SUCCESS = "momentary-success"
    SUCCESS_PER_ROBOT = "success-per-robot"


_RENDER = {
    BoardPlot.MOMENTARY_SUCCESS: plots.momentary_success_png,
    BoardPlot.SUCCESS_PER_ROBOT: plots.success_per_robot_png,
}


@router.get(
    "/{task}/{dataset}/plots/{plot}.png",
    operation_id="get_leaderboard_plot",
    response_class=Response,
    responses={**refusals(422), **_PNG},
)
def get_leaderboard_plot(
    task: TaskName,
    dataset: LabelPath,
    plot: BoardPlot,
    session: SessionDep,
    user: CurrentUser,
    robot_set: RobotSetQuery = STANDARD_ROBOT_SET,
    metric: MetricQuery = LeaderboardMetric.SUCCESS,
) -> Response:
    board = service.leaderboard(session, task, dataset, robot_set, metric)
    return _png(_RENDER[plot](board))
