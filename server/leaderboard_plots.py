"""The leaderboard's figures as PNG bytes: momentary success over an episode, success
per robot and the normalised performance per algorithm.

Each figure is a ``matplotlib.figure.Figure`` of its own drawn by the Agg canvas: no
pyplot, so no global figure state is shared between the server's threads (which draw
one figure at a time). A figure without data still renders, saying so.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    LeaderboardCell,
    LeaderboardMetric,
    LeaderboardPublic,
    TaskTablePublic,
)

from .leaderboard_export import NORMALISED_DECIMALS

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: every figure's size: FIGURE_SIZE_IN * DPI pixels
FIGURE_SIZE_IN = (6.4, 4.0)
DPI = 100
NO_DATA_TEXT = "no data"
#: bars take this share of a group's width on the x axis
GROUP_WIDTH = 0.8

_RENDER_LOCK = threading.Lock()
#: a robot an algorithm has no cell for
_NO_CELL = LeaderboardCell(values=[], mean=None, std=None, bold=False, stars=0, p_value=None)
_METRIC_LABELS = {LeaderboardMetric.SUCCESS: "success rate", LeaderboardMetric.RETURN: "return"}


def _render(title: str, draw: Callable[[Axes], bool]) -> bytes:
    """A figure of one axes titled ``title`` as PNG bytes; ``draw`` fills the axes and
    says whether it had anything to draw (if not, the axes say "no data")."""
    # imported here: matplotlib takes ~0.6 s to import, which every start of the API
    # would pay for the first figure's sake
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # matplotlib is not thread-safe even without pyplot (its font and text caches are
    # shared): the server's threads draw one figure at a time
    with _RENDER_LOCK:
        figure = Figure(figsize=FIGURE_SIZE_IN, dpi=DPI)
        FigureCanvasAgg(figure)
        axes = figure.add_subplot()
        axes.set_title(title)
        if not draw(axes):
            axes.clear()
            axes.set_title(title)
            _no_data(axes)
        buffer = io.BytesIO()
        # a fixed canvas (no tight bounding box): every figure has the same pixel size;
        # no Software metadata: the bytes depend on the data only
        figure.savefig(buffer, format="png", dpi=DPI, metadata={"Software": None})
    return buffer.getvalue()


def _no_data(axes: Axes) -> None:
    axes.text(
        0.5,
        0.5,
        NO_DATA_TEXT,
        horizontalalignment="center",
        verticalalignment="center",
        transform=axes.transAxes,
        fontsize="x-large",
        color="grey",
    )
    axes.set_xticks([])
    axes.set_yticks([])


def momentary_success_png(board: LeaderboardPublic) -> bytes:
    """One line per algorithm: the fraction of its episodes whose goal is achieved, bin
    by bin over the episode (x in seconds, at each bin's middle)."""

    def draw(axes: Axes) -> bool:
        curves = [row for row in board.rows if row.momentary_success]
        if not curves:
            return False
        for row in curves:
            bins = range(len(row.momentary_success))
            times = [(index + 0.5) * board.curve_bin_s for index in bins]
            axes.plot(times, row.momentary_success, label=row.algorithm)
        axes.set_xlim(left=0.0)
        axes.set_xlabel("time in episode (s)")
        axes.set_ylabel("fraction of episodes at the goal")
        axes.set_ylim(0.0, 1.0)
        axes.legend(loc="best")
        return True

    return _render(f"{board.task} / {board.dataset}: momentary success", draw)


def success_per_robot_png(board: LeaderboardPublic) -> bytes:
    """Grouped bars: robots on the x axis, one bar per algorithm (its mean over seeds of
    that robot's trials), the std over seeds as error bars."""
    metric = _METRIC_LABELS[board.metric]

    def draw(axes: Axes) -> bool:
        rows = [
            row
            for row in board.rows
            if any(row.per_robot.get(robot, _NO_CELL).mean is not None for robot in board.robots)
        ]
        if not rows:
            return False
        width = GROUP_WIDTH / len(rows)
        for index, row in enumerate(rows):
            positions: list[float] = []
            heights: list[float] = []
            errors: list[float] = []
            for robot_index, robot in enumerate(board.robots):
                cell = row.per_robot.get(robot, _NO_CELL)
                if cell.mean is None:
                    continue
                positions.append(robot_index - GROUP_WIDTH / 2 + (index + 0.5) * width)
                heights.append(cell.mean)
                errors.append(cell.std or 0.0)
            axes.bar(positions, heights, width=width, yerr=errors, capsize=3, label=row.algorithm)
        axes.set_xticks(range(len(board.robots)), board.robots)
        axes.set_xlabel("robot")
        axes.set_ylabel(f"{metric} (mean ± std over seeds)")
        axes.legend(loc="best")
        return True

    return _render(f"{board.task} / {board.dataset}: {metric} per robot", draw)


def normalised_png(table: TaskTablePublic) -> bytes:
    """One bar per algorithm: its mean over the task's datasets of mean / data (1 is the
    datasets' own level, drawn as a line)."""

    def draw(axes: Axes) -> bool:
        present = [
            (name, value)
            for name in table.algorithms
            if (value := table.normalised.get(name)) is not None
        ]
        if not present:
            return False
        positions = range(len(present))
        bars = axes.bar(positions, [value for _, value in present], width=GROUP_WIDTH)
        axes.bar_label(bars, fmt=f"%.{NORMALISED_DECIMALS}f")
        axes.set_xticks(positions, [name for name, _ in present])
        axes.axhline(1.0, color="grey", linestyle="--", linewidth=1)
        # the line's name just right of the axes, at its height
        axes.text(
            1.0, 1.0, " data", transform=axes.get_yaxis_transform(), color="grey", va="center"
        )
        axes.margins(y=0.1)
        axes.set_ylabel("mean / data, averaged over datasets")
        return True

    return _render(f"{table.task}: normalised {_METRIC_LABELS[table.metric]}", draw)
