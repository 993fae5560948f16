"""A job's results: per-episode metrics, their aggregate, ``results.json``, plot and table.

Metric names and definitions are the seed's (``trifinger_rl_datasets.Evaluation``):

- ``success``: 1 if the goal is achieved at the last step of a completed episode, else 0;
- ``transient_success``: 1 if the goal is achieved at any step;
- ``mean_momentary_success``: fraction of the steps run at which the goal is achieved;
- ``return``: sum of rewards; ``max_reward``: largest reward (0.0 for an empty episode, as
  the seed starts its maximum at 0).

Each episode also keeps its momentary success over time, in bins of ``CURVE_BIN_STEPS``
steps (the fraction of the bin's steps at which the goal is achieved); the aggregate's
``momentary_success_curve`` averages them over the episodes, a step an episode did not run
counting as not achieved. The leaderboard pools these curves into the paper's
"momentary success over time" figure.

An episode that did not complete keeps its metrics over the steps it ran, but never counts
as a success. Every value is a plain Python type, so ``json.dumps`` always works;
non-finite floats become ``None`` because strict JSON has no NaN.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, TICKS_PER_STEP, Task

#: Metrics that are averaged over the episodes of a job.
METRICS = ("success", "transient_success", "mean_momentary_success", "return", "max_reward")
STEP_SECONDS = TICKS_PER_STEP / TICKS_PER_SECOND
#: steps per bin of the momentary-success curve: 0.2 s, 75 bins for a Push episode
CURVE_BIN_STEPS = 10

#: bins of the policy-latency histogram between 0 and twice the task's budget (the
#: observation-action delay); slower answers are counted apart, as ``above_ms``
LATENCY_HISTOGRAM_BINS = 20
LATENCY_HISTOGRAM_SPAN = 2.0

Summary = dict[str, Any]


def latency_budget_ms(task: Task) -> float:
    """The policy's time per step: the task's fixed observation-action delay."""
    return float(task.obs_action_delay * 1000.0 / TICKS_PER_SECOND)


def latency_histogram(latency_ms: np.ndarray, budget_ms: float) -> dict[str, Any]:
    """Counts of the policy's answer times in :data:`LATENCY_HISTOGRAM_BINS` bins from 0
    to ``LATENCY_HISTOGRAM_SPAN`` x the budget; ``over_budget`` counts the answers
    slower than the budget, ``above_ms`` those beyond the last bin, ``unanswered`` the
    steps without an answer (NaN)."""
    answered = latency_ms[np.isfinite(latency_ms)]
    top = LATENCY_HISTOGRAM_SPAN * budget_ms
    counts, edges = np.histogram(
        np.clip(answered, 0.0, None), bins=LATENCY_HISTOGRAM_BINS, range=(0.0, top)
    )
    return {
        "budget_ms": budget_ms,
        "edges_ms": [round(float(e), 6) for e in edges],
        "counts": [int(c) for c in counts],
        "above_ms": int(np.count_nonzero(answered > top)),
        "over_budget": int(np.count_nonzero(answered > budget_ms)),
        "unanswered": int(latency_ms.size - answered.size),
    }


def merged_latency_histogram(summaries: list[Summary]) -> dict[str, Any] | None:
    """The episodes' histograms added up (they share the task's bins)."""
    histograms = [
        s["policy_latency_histogram"] for s in summaries if s.get("policy_latency_histogram")
    ]
    if not histograms:
        return None
    merged = dict(histograms[0])
    for key in ("above_ms", "over_budget", "unanswered"):
        merged[key] = sum(int(h[key]) for h in histograms)
    merged["counts"] = [
        int(sum(column)) for column in zip(*(h["counts"] for h in histograms), strict=True)
    ]
    return merged


def mean_bins(values: np.ndarray) -> list[float | None]:
    """The mean of each ``CURVE_BIN_STEPS`` steps (the last bin may be shorter)."""
    return [
        _json_float(values[start : start + CURVE_BIN_STEPS].mean())
        for start in range(0, values.size, CURVE_BIN_STEPS)
    ]


def json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities as None, at any depth (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _json_float(x: float | np.floating[Any]) -> float | None:
    value = float(x)
    return value if math.isfinite(value) else None


def momentary_success_bins(achieved: np.ndarray) -> list[float]:
    """The fraction of each ``CURVE_BIN_STEPS`` steps at which the goal is achieved (the
    last bin may be shorter)."""
    return [
        float(achieved[start : start + CURVE_BIN_STEPS].mean())
        for start in range(0, achieved.size, CURVE_BIN_STEPS)
    ]


def momentary_success_curve(summaries: list[Summary]) -> list[float]:
    """The episodes' curves averaged bin by bin; a bin an episode lacks (it ended early)
    counts as 0, not achieved."""
    curves = [s.get("momentary_success_bins") or [] for s in summaries]
    n_bins = max((len(c) for c in curves), default=0)
    if not curves or n_bins == 0:
        return []
    padded = np.zeros((len(curves), n_bins))
    for row, curve in zip(padded, curves, strict=True):
        row[: len(curve)] = curve
    return [float(v) for v in padded.mean(axis=0)]


def episode_summary(record: EpisodeRecord, budget_ms: float | None = None) -> Summary:
    """The seed's metrics of one episode plus timing and identity; JSON-ready. With the
    task's ``budget_ms`` (:func:`latency_budget_ms`), the policy-latency histogram too."""
    n = record.n_steps
    achieved = np.asarray(record.achieved, dtype=bool)
    rewards = np.asarray(record.rewards, dtype=np.float64)
    late_ticks = np.asarray(record.late_ticks)
    completed = record.end is EpisodeEnd.COMPLETED
    # Latencies of steps the policy never answered may be NaN; they are counted as late.
    all_latency_ms = np.asarray(record.policy_latency_s, dtype=np.float64) * 1000.0
    latency_ms = all_latency_ms[np.isfinite(all_latency_ms)]

    def percentile(q: float) -> float | None:
        return _json_float(np.percentile(latency_ms, q)) if latency_ms.size else None

    return {
        "episode_index": int(record.episode_index),
        "robot_id": int(record.robot_id),
        "success": int(completed and n > 0 and bool(achieved[-1])),
        "transient_success": int(bool(achieved.any())),
        "mean_momentary_success": float(achieved.mean()) if n else 0.0,
        "return": _json_float(rewards.sum()),
        "max_reward": _json_float(max(0.0, float(rewards.max()))) if n else 0.0,
        "n_steps": int(n),
        "late_steps": int(np.count_nonzero(late_ticks > 0)),
        "max_late_ticks": max(0, int(late_ticks.max())) if n else 0,
        "policy_latency_p50_ms": percentile(50),
        "policy_latency_p99_ms": percentile(99),
        "goal": {
            "position": [float(v) for v in np.asarray(record.goal.position).ravel()],
            "orientation": [float(v) for v in np.asarray(record.goal.orientation).ravel()],
        },
        "end": record.end.value,
        "message": str(record.message),
        "duration_s": _json_float(record.duration_s),
        "momentary_success_bins": momentary_success_bins(achieved),
        "reward_bins": mean_bins(rewards),
        "policy_latency_histogram": None
        if budget_ms is None
        else latency_histogram(all_latency_ms, budget_ms),
    }


def aggregate(summaries: list[Summary]) -> dict[str, Any]:
    """Mean and population std (numpy's default) of each metric over all episodes.

    Failed episodes are included (with success 0), so a policy that crashes is not
    rewarded for it; ``n_completed`` tells how many ran to the end. Metrics that are
    ``None`` in some episode (non-finite) are averaged over the others.
    """
    result: dict[str, Any] = {
        "n_episodes": len(summaries),
        "n_completed": sum(1 for s in summaries if s["end"] == EpisodeEnd.COMPLETED.value),
        "late_steps": int(sum(int(s["late_steps"]) for s in summaries)),
        "curve_bin_steps": CURVE_BIN_STEPS,
        #: seconds per policy step, for plotting the bins over time
        "step_s": STEP_SECONDS,
        "momentary_success_curve": momentary_success_curve(summaries),
        "policy_latency_histogram": merged_latency_histogram(summaries),
    }
    for name in METRICS:
        values = np.array([s[name] for s in summaries if s[name] is not None], dtype=np.float64)
        if values.size:
            result[name] = {
                "mean": _json_float(values.mean()),
                "std": _json_float(values.std()),
            }
        else:
            result[name] = {"mean": None, "std": None}
    return result


def results_document(task: Task, robot_id: int, summaries: list[Summary]) -> dict[str, Any]:
    return {
        "task": task.name.value,
        "robot_id": int(robot_id),
        "episodes": summaries,
        "aggregate": aggregate(summaries),
    }


def write_results(
    path: Path, task: Task, robot_id: int, summaries: list[Summary]
) -> dict[str, Any]:
    """Write ``results.json`` at ``path`` (the file's path) atomically; return the document.

    Readers (the uploader, the CLI) never see a half-written file: the JSON goes to a
    temporary file in the same directory, which then replaces ``path``.
    """
    path = Path(path)
    document = results_document(task, robot_id, summaries)
    # allow_nan=False: a NaN that slipped through must fail here, not in a strict reader.
    text = json.dumps(document, indent=2, allow_nan=False) + "\n"
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; results are meant to be read by the uploader and users.
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as tmp:
            tmp.write(text)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return document


def plot_rewards(path: Path, records: list[EpisodeRecord], task: Task) -> None:
    """PNG of reward over time, one line per episode; the legend says which succeeded.

    A star marks the last step of a successful episode, a cross that of a failed one.
    """
    # matplotlib costs seconds to import: only the plot needs it, not the worker's start
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Figure + Agg canvas instead of pyplot: no global backend state, nothing to close,
    # and safe on a headless robot PC without ``matplotlib.use``.
    fig = Figure(figsize=(10, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    robot_ids = sorted({int(r.robot_id) for r in records})
    robots = ", ".join(str(r) for r in robot_ids) if robot_ids else "-"
    ax.set_title(f"{task.name.value}: reward per step, robot {robots}")
    ax.set_xlabel("time in episode [s]")
    ax.set_ylabel("reward")
    # A little room on the right so the end markers of full episodes are not clipped.
    ax.set_xlim(0.0, task.episode_length * STEP_SECONDS * 1.02)
    ax.grid(True, alpha=0.3)
    for record in records:
        summary = episode_summary(record)
        n = record.n_steps
        t = np.arange(n) * STEP_SECONDS
        rewards = np.asarray(record.rewards, dtype=np.float64)
        if summary["success"]:
            outcome = "success"
        elif record.end is EpisodeEnd.COMPLETED:
            outcome = "no success"
        else:
            outcome = record.end.value
        (line,) = ax.plot(
            t, rewards, linewidth=1.0, label=f"episode {record.episode_index}: {outcome}"
        )
        if n:
            ax.plot(
                t[-1],
                rewards[-1],
                marker="*" if summary["success"] else "X",
                markersize=12,
                color=line.get_color(),
                markeredgecolor="black",
            )
    if records:
        ax.legend(loc="upper left", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no episodes", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _mean_std(stat: dict[str, Any], digits: int = 3) -> str:
    return f"{_fmt(stat['mean'], digits)} ± {_fmt(stat['std'], digits)}"


def results_table(document: dict[str, Any]) -> Table:
    """Per-episode rows and a mean ± std row, as the CLI shows at the end of a run."""
    agg = document["aggregate"]
    table = Table(
        title=f"{document['task']} on robot {document['robot_id']}: "
        f"{agg['n_completed']}/{agg['n_episodes']} episodes completed"
    )
    table.add_column("episode", justify="right")
    table.add_column("end")
    table.add_column("success", justify="right")
    table.add_column("transient", justify="right")
    table.add_column("mean momentary", justify="right")
    table.add_column("return", justify="right")
    table.add_column("late steps", justify="right")
    for ep in document["episodes"]:
        table.add_row(
            str(ep["episode_index"]),
            ep["end"],
            str(ep["success"]),
            str(ep["transient_success"]),
            _fmt(ep["mean_momentary_success"]),
            _fmt(ep["return"], 1),
            str(ep["late_steps"]),
        )
    table.add_section()
    table.add_row(
        "mean ± std",
        "",
        _mean_std(agg["success"], 2),
        _mean_std(agg["transient_success"], 2),
        _mean_std(agg["mean_momentary_success"]),
        _mean_std(agg["return"], 1),
        f"{agg['late_steps']} total",
        style="bold",
    )
    return table


def format_results_table(document: dict[str, Any], width: int = 120) -> str:
    """The table of :func:`results_table` as plain text (logs, ``--no-color`` output)."""
    buffer = io.StringIO()
    Console(file=buffer, width=width, no_color=True, color_system=None).print(
        results_table(document)
    )
    return buffer.getvalue()
