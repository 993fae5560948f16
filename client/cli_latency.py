"""The latency summary of ``trifinger-submit results JOB``: each episode's policy latency
(p50, p99), its answers over the budget and its late steps, then the job's latency
histogram as a text bar chart with the task's budget marked.

The figures are results.json's (``worker/results.py``): ``policy_latency_p50_ms`` and
``policy_latency_p99_ms`` of each episode, and ``policy_latency_histogram`` of each
episode and of the aggregate: ``counts`` of the answer times in the bins between
``edges_ms`` (from 0 to twice ``budget_ms``), ``above_ms`` the answers beyond the last
bin, ``over_budget`` those slower than the budget, ``unanswered`` the steps the policy
never answered. Late steps are steps whose action came after its tick. Results written
before a figure existed show "-" for it (and no chart without the histogram).
"""

from __future__ import annotations

import math
from typing import Any

from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from .cli_format import fmt

#: characters of the longest bar
BAR_WIDTH = 40


def _ms(value: float) -> str:
    return f"{round(value, 2):g}"


def histogram_of(summary: Any) -> dict[str, Any] | None:
    """A usable ``policy_latency_histogram`` of an episode or the aggregate, else None."""
    histogram = summary.get("policy_latency_histogram") if isinstance(summary, dict) else None
    if not isinstance(histogram, dict):
        return None
    counts, edges = histogram.get("counts"), histogram.get("edges_ms")
    if not isinstance(counts, list) or not isinstance(edges, list):
        return None
    if len(edges) != len(counts) + 1 or not isinstance(histogram.get("budget_ms"), int | float):
        return None
    return histogram


def episode_latency_table(document: dict[str, Any]) -> Table:
    """One row per episode: p50 and p99 of the policy's answer time, answers over the
    budget, late steps, steps without an answer."""
    table = Table(title="policy latency per episode", header_style="bold")
    for column in ("Episode", "p50 ms", "p99 ms", "Over budget", "Late steps", "Unanswered"):
        table.add_column(column, justify="right")
    for episode in document.get("episodes") or []:
        histogram = histogram_of(episode) or {}
        table.add_row(
            str(int(episode.get("episode_index", 0)) + 1),
            fmt(episode.get("policy_latency_p50_ms"), 2),
            fmt(episode.get("policy_latency_p99_ms"), 2),
            fmt(histogram.get("over_budget")),
            fmt(episode.get("late_steps")),
            fmt(histogram.get("unanswered")),
        )
    return table


def _bar(count: int, largest: int) -> str:
    if count <= 0:
        return ""
    # every non-empty bin gets at least one block: a few slow answers stay visible
    return "█" * max(1, round(BAR_WIDTH * count / largest))


def latency_chart(histogram: dict[str, Any]) -> Table:
    """The histogram as one row per bin (range, bar, count), a line at the budget, the
    bins past it in yellow, then the answers beyond the last bin and the unanswered."""
    budget = float(histogram["budget_ms"])
    edges = [float(e) for e in histogram["edges_ms"]]
    counts = [int(c) for c in histogram["counts"]]
    above = int(histogram.get("above_ms") or 0)
    unanswered = int(histogram.get("unanswered") or 0)
    largest = max([*counts, above, unanswered, 1])
    chart = Table.grid(padding=(0, 1))
    chart.add_column(justify="right", no_wrap=True)
    chart.add_column(no_wrap=True)
    chart.add_column(justify="right")
    marked = False
    for low, high, count in zip(edges, edges[1:], counts, strict=False):
        past = low >= budget or math.isclose(low, budget)
        if past and not marked:
            chart.add_row("", Text(f"┄┄ budget {_ms(budget)} ms ┄┄", style="bold red"), "")
            marked = True
        style = "yellow" if past else "green"
        chart.add_row(
            f"{_ms(low)}–{_ms(high)} ms", Text(_bar(count, largest), style=style), str(count)
        )
    if not marked:  # the budget is past the last bin: the line goes beneath it
        chart.add_row("", Text(f"┄┄ budget {_ms(budget)} ms ┄┄", style="bold red"), "")
    chart.add_row(f"> {_ms(edges[-1])} ms", Text(_bar(above, largest), style="red"), str(above))
    if unanswered:
        chart.add_row("unanswered", Text(_bar(unanswered, largest), style="red"), str(unanswered))
    return chart


def latency_line(aggregate: dict[str, Any]) -> str:
    """ "N steps over the 10 ms budget, M late" (and the unanswered ones) for the job."""
    late = aggregate.get("late_steps")
    histogram = histogram_of(aggregate)
    if histogram is None:
        return f"{fmt(late)} late steps (these results have no latency histogram)"
    line = (
        f"{int(histogram.get('over_budget') or 0)} steps over the "
        f"{_ms(float(histogram['budget_ms']))} ms budget, {fmt(late)} late"
    )
    unanswered = int(histogram.get("unanswered") or 0)
    return line + (f", {unanswered} unanswered" if unanswered else "")


def latency_summary(document: dict[str, Any]) -> RenderableType:
    """The whole summary: the episodes' table, the job's chart and its one-line total."""
    aggregate = document.get("aggregate") or {}
    parts: list[RenderableType] = [episode_latency_table(document)]
    histogram = histogram_of(aggregate)
    if histogram is not None:
        parts.append(Text("policy latency, all episodes", style="bold"))
        parts.append(latency_chart(histogram))
    parts.append(Text(latency_line(aggregate)))
    return Group(*parts)
