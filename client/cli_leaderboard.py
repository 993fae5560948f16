"""``trifinger-submit leaderboard``: the algorithms of a task and dataset, compared.

    trifinger-submit leaderboard push real-expert
    trifinger-submit leaderboard push real-expert --per-robot
    trifinger-submit leaderboard push --format latex > push-table.tex   # the paper's table
    trifinger-submit leaderboard lift real-expert --robot-set holdout --metric return

CSV, Markdown and LaTeX come from the server as they are (one export for everybody);
``table`` is drawn here from the JSON answer.
"""

from __future__ import annotations

import enum
from typing import Annotated

import typer
from rich.console import Group, RenderableType
from rich.table import Table

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    Comparison,
    LeaderboardCell,
    LeaderboardMetric,
    LeaderboardPublic,
    TaskTablePublic,
)
from trifinger_cluster.policy_interface.protocol.names import TaskName

from .cli_common import JsonOption, TokenOption, UrlOption, examples, print_json, session
from .terminal_text import escape


class BoardFormat(enum.StrEnum):
    TABLE = "table"
    CSV = "csv"
    MARKDOWN = "markdown"
    LATEX = "latex"


EXAMPLES = examples(
    "trifinger-submit",
    "leaderboard push real-expert",
    "leaderboard push real-expert --per-robot",
    "leaderboard push --format latex        # rows datasets, columns algorithms",
    "leaderboard lift real-expert --robot-set holdout --metric return",
)


def _digits(metric: LeaderboardMetric) -> int:
    return 2 if metric is LeaderboardMetric.SUCCESS else 1


def cell_text(cell: LeaderboardCell | None, digits: int) -> str:
    """``0.84 ± 0.06 **`` with the best in bold; ``-`` without values."""
    if cell is None or cell.mean is None:
        return "-"
    std = "" if cell.std is None else f" ± {cell.std:.{digits}f}"
    text = f"{cell.mean:.{digits}f}{std}"
    if cell.bold:
        text = f"[bold]{text}[/bold]"
    return text + (" " + "*" * cell.stars if cell.stars else "")


def _optional(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def method_text(ddof: int, comparison: Comparison) -> str:
    against = "all other algorithms" if comparison is Comparison.ALL_OTHERS else "the second best"
    return (
        f"mean ± std over seeds (ddof={ddof}); * p < 0.05, ** p < 0.01, "
        f"Welch's t-test of the best against {against}"
    )


def board_table(board: LeaderboardPublic, per_robot: bool) -> Group:
    digits = _digits(board.metric)
    data = _optional(board.data, digits)
    source = f" ({escape(board.data_source)})" if board.data_source else ""
    head = (
        f"[bold]{board.task} / {escape(board.dataset)}[/bold], robot set "
        f"{escape(board.robot_set)}: {board.metric}; data {data}{source}"
    )
    table = Table(
        "algorithm",
        str(board.metric),
        "normalised",
        "seeds",
        "trials",
        "failed",
        "missing",
        "campaign",
    )
    for row in board.rows:
        table.add_row(
            escape(row.algorithm),
            cell_text(row.cell, digits),
            _optional(row.normalised),
            row.seeds_text,
            str(row.n_counted),
            str(row.n_failed),
            str(row.n_missing),
            escape(row.campaign),
        )
    parts: list[RenderableType] = [head, table]
    if per_robot:
        robots = Table("algorithm", *board.robots, title="per robot")
        for row in board.rows:
            robots.add_row(
                escape(row.algorithm),
                *(cell_text(row.per_robot.get(r), digits) for r in board.robots),
            )
        parts.append(robots)
    parts.append(method_text(board.ddof, board.comparison))
    return Group(*parts)


def task_table(table: TaskTablePublic) -> Group:
    digits = _digits(table.metric)
    grid = Table("dataset", "data", *table.algorithms)
    for row in table.rows:
        grid.add_row(
            escape(row.dataset),
            _optional(row.data, digits),
            *(cell_text(row.cells.get(a), digits) for a in table.algorithms),
        )
    grid.add_row(
        "normalised",
        "",
        *(
            f"{_optional(table.normalised.get(a))} ({table.normalised_over.get(a, 0)})"
            for a in table.algorithms
        ),
    )
    head = f"[bold]{table.task}[/bold], robot set {escape(table.robot_set)}: {table.metric}"
    return Group(head, grid, method_text(table.ddof, table.comparison))


def leaderboard(
    task: Annotated[TaskName, typer.Argument(help="push or lift.")],
    dataset: Annotated[
        str | None,
        typer.Argument(help="The dataset (default: the task's table over all datasets)."),
    ] = None,
    output_format: Annotated[
        BoardFormat, typer.Option("--format", help="table, csv, markdown or latex.")
    ] = BoardFormat.TABLE,
    robot_set: Annotated[
        str | None,
        typer.Option("--robot-set", help="A named robot set's board, e.g. holdout."),
    ] = None,
    metric: Annotated[
        LeaderboardMetric, typer.Option("--metric", help="success or return.")
    ] = LeaderboardMetric.SUCCESS,
    comparison: Annotated[
        Comparison | None,
        typer.Option(
            "--comparison",
            help="Whom the best must beat for a star (default: all-others on push, "
            "second-best on lift, as in the paper).",
        ),
    ] = None,
    per_robot: Annotated[
        bool, typer.Option("--per-robot", help="Also each robot's results (table format).")
    ] = False,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """The leaderboard: mean ± std over seeds, the best bold, Welch's stars."""
    with session(url, token, as_json) as cli:
        if output_format is not BoardFormat.TABLE:
            text = cli.client.leaderboard_export(
                task,
                dataset,
                output_format.value,
                robot_set=robot_set,
                metric=metric,
                comparison=comparison,
            )
            cli.out.file.write(text)
            cli.out.file.flush()
            return
        if dataset is None:
            found_table = cli.client.task_table(
                task, robot_set=robot_set, metric=metric, comparison=comparison
            )
            if as_json:
                print_json(found_table)
            else:
                cli.out.print(task_table(found_table))
            return
        board = cli.client.leaderboard(
            task, dataset, robot_set=robot_set, metric=metric, comparison=comparison
        )
        if as_json:
            print_json(board)
        elif not board.rows:
            cli.out.print(
                f"no campaign on {task} / {dataset} yet (trifinger-submit campaign create ...)"
            )
        else:
            cli.out.print(board_table(board, per_robot))
