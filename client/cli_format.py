"""How ``trifinger-submit`` shows jobs, episodes and evaluations: rich tables and the
styled state words they share."""

from __future__ import annotations

from typing import Any

from rich.console import Group
from rich.table import Table
from rich.text import Text

from trifinger_cluster.policy_interface.protocol.names import JobStatus, VideoState

from .api import Attempt, Evaluation, Job, JobTimeline, Robot, TrialStatus
from .terminal_text import escape


def fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def yes_no(value: Any) -> str:
    if value is None:
        return "-"
    return "[green]yes[/green]" if value else "no"


def mean_std(summary: Any, digits: int = 3) -> str:
    if not isinstance(summary, dict) or summary.get("mean") is None:
        return "-"
    mean, std = float(summary["mean"]), summary.get("std")
    return f"{mean:.{digits}f} ± {float(std or 0.0):.{digits}f}"


_STATE_STYLE = {
    JobStatus.SUCCEEDED: "green",
    JobStatus.FAILED: "red",
    JobStatus.CANCELLED: "yellow",
    JobStatus.TIMED_OUT: "yellow",
    JobStatus.HOST_ERROR: "magenta",
    JobStatus.RUNNING: "cyan",
}


def _styled(word: str, styles: dict[str, str]) -> str:
    style = styles.get(word)
    return f"[{style}]{word}[/{style}]" if style else word


def state_text(state: str) -> str:
    return _styled(state, _STATE_STYLE)


def job_where(job: Job) -> str:
    commit = (job.commit or job.ref)[:8]
    return f"{job.repository}@{commit}"


def jobs_table(jobs: list[Job]) -> Table:
    table = Table(show_edge=False, header_style="bold")
    for column in ("ID", "State", "Task", "Repository @ commit", "Robot", "Progress", "Created"):
        table.add_column(column, no_wrap=column in ("ID", "State"))
    for job in jobs:
        if job.waiting_reason:
            progress = f"waiting for {job.requested_robot}"
        elif job.state == JobStatus.QUEUED:
            progress = f"position {job.queue_position}" if job.queue_position else "queued"
        else:
            p = job.progress
            progress = f"ep {p.episode}/{p.n_episodes}, step {p.step}/{p.episode_length}"
        table.add_row(
            str(job.id),
            state_text(job.state),
            job.task,
            escape(job_where(job)),
            job.robot or job.requested_robot or "-",
            progress,
            job.created_at.strftime("%Y-%m-%d %H:%M"),
        )
    return table


def _runs_on(job: Job) -> str:
    return f"- (runs on {job.requested_robot})" if job.requested_robot else "-"


def attempt_text(attempt: Attempt) -> str:
    """One attempt: where it ran, how it ended and why (the text of a status row)."""
    text = f"{attempt.robot or '-'}: {state_text(attempt.state)}"
    return text + (f": {escape(attempt.error)}" if attempt.error else "")


_VIDEO_STYLE = {
    VideoState.READY: "green",
    VideoState.RENDERING: "cyan",
    VideoState.PENDING: "cyan",
    VideoState.UNAVAILABLE: "yellow",
}

_VIDEO_NOTE = {
    VideoState.OFF: "not asked for",
    VideoState.PENDING: "the robot renders them after the job",
    VideoState.RENDERING: "the robot is rendering them",
    VideoState.READY: "episode-000.mp4, ... among the files",
}


def video_note(job: Job) -> str:
    """Why the job's videos are where they are: the robot's message, else what the state
    means."""
    return job.video_message or _VIDEO_NOTE.get(job.video_state, "")


def video_text(job: Job) -> str:
    """Where the job's episode videos stand, and why."""
    note = video_note(job)
    return _styled(job.video_state.value, _VIDEO_STYLE) + (f" ({escape(note)})" if note else "")


def timeline_text(timeline: JobTimeline) -> str:
    """``queued 0.4 s -> preparing 12 s -> running 41 s (now) -> ...`` (states only)."""
    parts = []
    for entry in timeline.entries:
        if entry.kind != "state":
            continue
        text = entry.state
        if entry.duration_s is not None:
            text += f" {_seconds(entry.duration_s)}"
        if entry.current:
            text += " (now)"
        parts.append(text)
    return " -> ".join(parts)


def _seconds(value: float) -> str:
    return f"{value:.1f} s" if value < 60 else f"{value / 60:.1f} min"


def job_detail(job: Job, page_url: str | None = None, timeline: JobTimeline | None = None) -> Table:
    """The ``status JOB`` view; ``page_url`` is the job's page on the dashboard,
    ``timeline`` its states with their durations."""
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    p = job.progress
    rows: list[tuple[str, str]] = [
        ("job", str(job.id)),
        ("state", state_text(job.state)),
        ("task", f"{job.task}, {job.n_episodes} episode(s), clock {job.clock}"),
        ("repository", escape(job.repository)),
        ("ref", escape(job.ref) + (f" (commit {job.commit})" if job.commit else "")),
        ("robot", job.robot or _runs_on(job)),
    ]
    if job.state == JobStatus.QUEUED:
        rows.append(("queue position", str(job.queue_position or "-")))
        if job.waiting_reason:
            rows.append(("waiting", f"[yellow]{escape(job.waiting_reason)}[/yellow]"))
    else:
        rows.append(
            ("progress", f"episode {p.episode}/{p.n_episodes}, step {p.step}/{p.episode_length}")
        )
    if timeline is not None and timeline.entries:
        rows.append(("timeline", escape(timeline_text(timeline))))
    if len(job.attempts) > 1:
        rows.extend((f"attempt {a.attempt}", attempt_text(a)) for a in job.attempts)
    if job.error:
        rows.append(("error", f"[red]{escape(job.error)}[/red]"))
    if job.results:
        rows.append(("success", mean_std(job.results.get("success"))))
        rows.append(("return", mean_std(job.results.get("return"))))
    if job.is_finished:  # before the end, the videos are only ever pending
        rows.append(("videos", video_text(job)))
    rows.append(("created", job.created_at.isoformat(timespec="seconds")))
    if job.finished_at:
        rows.append(("finished", job.finished_at.isoformat(timespec="seconds")))
    if page_url:
        rows.append(("page", escape(page_url)))
    for key, value in rows:
        table.add_row(key, value)
    return table


def episodes_table(job: Job, document: dict[str, Any] | None) -> Table:
    """Per-episode success, transient success, return and lateness; the aggregate beneath."""
    table = Table(title=f"job {job.id}: {job.task} on {job.robot or '-'}", header_style="bold")
    for column in ("Episode", "Success", "Transient success", "Return", "Late steps", "End"):
        table.add_column(column, justify="right" if column != "End" else "left")
    episodes = (document or {}).get("episodes") or []
    for episode in episodes:
        table.add_row(
            str(int(episode.get("episode_index", 0)) + 1),
            yes_no(episode.get("success")),
            yes_no(episode.get("transient_success")),
            fmt(episode.get("return")),
            fmt(episode.get("late_steps")),
            escape(str(episode.get("end", "-"))),
        )
    aggregate = (document or {}).get("aggregate") or job.results or {}
    if aggregate:
        table.add_section()
        table.add_row(
            "mean ± std",
            mean_std(aggregate.get("success"), 2),
            mean_std(aggregate.get("transient_success"), 2),
            mean_std(aggregate.get("return")),
            fmt(aggregate.get("late_steps")),
            f"{aggregate.get('n_completed', '-')}/{aggregate.get('n_episodes', '-')} completed",
        )
    return table


_TRIAL_STYLE = {
    TrialStatus.SUCCEEDED: "green",
    TrialStatus.FAILED: "red",
    TrialStatus.CANCELLED: "yellow",
    TrialStatus.HOST_ERROR: "red",
    TrialStatus.MISSING: "red",
    TrialStatus.WAITING: "yellow",
}


def _trial_status(status: str) -> str:
    return _styled(status, _TRIAL_STYLE)


def evaluation_table(evaluation: Evaluation) -> Group:
    """Each robot's trial (failed and missing ones shown, not counted), the mean ± std
    across the succeeded ones, what that is over, and why the rest is not there."""
    table = Table(
        title=f"evaluation e{evaluation.id}: {evaluation.task}, {evaluation.n_robots} robot(s), "
        f"{evaluation.n_trials} trials in the aggregate",
        header_style="bold",
    )
    for column in ("Robot", "Job", "Trial", "Success", "Transient success", "Return", "Late"):
        table.add_column(column, justify="left" if column in ("Robot", "Trial") else "right")
    jobs = {j.id: j for j in evaluation.jobs}
    for trial in evaluation.trials:
        results = jobs[trial.job_id].results or {}
        counted = trial.status is TrialStatus.SUCCEEDED
        table.add_row(
            trial.robot,
            str(trial.job_id),
            _trial_status(trial.status),
            mean_std(results.get("success"), 2) if counted else "-",
            mean_std(results.get("transient_success"), 2) if counted else "-",
            mean_std(results.get("return")) if counted else "-",
            fmt(results.get("late_steps")) if counted else "-",
        )
    table.add_section()
    agg = {k: v.model_dump() for k, v in evaluation.aggregate.items()}
    table.add_row(
        "across robots",
        "",
        evaluation.state,
        mean_std(agg.get("success"), 2),
        mean_std(agg.get("transient_success"), 2),
        mean_std(agg.get("return")),
        "",
    )
    notes = [Text(f"mean ± std {evaluation.aggregate_scope}")]
    for trial in evaluation.trials:
        if trial.status is not TrialStatus.SUCCEEDED and trial.reason:
            status = _trial_status(trial.status)
            notes.append(
                Text.from_markup(f"{escape(trial.robot)} ({status}): {escape(trial.reason)}")
            )
    return Group(table, *notes)


def robots_table(robots: list[Robot]) -> Table:
    """The fleet as a researcher sees it: each robot's state, job and last self-test."""
    table = Table(title="robots", show_edge=False, header_style="bold")
    for column in ("Robot", "Backend", "State", "Job", "Last self-test"):
        table.add_column(column)
    for r in robots:
        test = r.last_self_test or {}
        table.add_row(
            r.name,
            r.backend,
            r.state + (f" ({escape(r.state_reason)})" if r.state_reason else ""),
            str(r.current_job_id or "-"),
            "-" if not test else ("passed" if test.get("passed") else "[red]failed[/red]"),
        )
    return table
