"""The ``trifinger-submit`` commands about jobs already submitted: status, list, watch,
logs, results, cancel."""

from __future__ import annotations

import re
from typing import Annotated, Any

import typer

from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, JobStatus

from .cli_common import (
    JsonOption,
    TimeoutOption,
    TokenOption,
    UrlOption,
    print_json,
    print_json_line,
    session,
)
from .cli_format import evaluation_table, job_detail, jobs_table, robots_table, state_text
from .cli_latency import latency_summary
from .cli_watch import exit_for, show_job_results, watch_job
from .exit_codes import exit_for_state
from .terminal_text import escape


def parse_target(target: str) -> tuple[str, int]:
    match = re.fullmatch(r"(?:(e|eval|evaluation)[:/-]?)?(\d+)", target.strip(), re.IGNORECASE)
    if not match:
        raise typer.BadParameter(f"{target!r}: give a job id (42) or an evaluation (e7)")
    return ("evaluation" if match.group(1) else "job"), int(match.group(2))


def status(
    job: Annotated[
        int | None, typer.Argument(help="A job id (default: an overview).", show_default=False)
    ] = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """A job's state and progress; without JOB, the robots and your active jobs."""
    with session(url, token, as_json) as cli:
        if job is not None:
            found = cli.client.get_job(job)
            if as_json:
                print_json(found)
            else:
                timeline = cli.client.job_timeline(job)
                cli.out.print(job_detail(found, cli.client.job_page_url(job), timeline))
            return
        robots = cli.client.list_robots()
        active = [
            j
            for s in (JobStatus.QUEUED, *sorted(ACTIVE_STATES))
            for j in cli.client.list_jobs(s).data
        ]
        active.sort(key=lambda j: j.id)
        if as_json:
            print_json({"robots": robots, "jobs": active})
            return
        cli.out.print(robots_table(robots))
        if active:
            cli.out.print(jobs_table(active))
        else:
            cli.out.print("You have no queued or running jobs.")


def list_command(
    state: Annotated[
        str | None, typer.Option("--state", help="Only jobs in this state.", show_default=False)
    ] = None,
    all_jobs: Annotated[
        bool, typer.Option("--all", help="Every job, not just the latest.")
    ] = False,
    limit: Annotated[int, typer.Option("--limit", min=1, max=500, help="How many.")] = 20,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Your jobs, newest first (the latest 20 unless --all)."""
    with session(url, token, as_json) as cli:
        if all_jobs:
            jobs = list(cli.client.iter_jobs(state))
            count = len(jobs)
        else:
            page = cli.client.list_jobs(state, limit=limit)
            jobs, count = page.data, page.count
        if as_json:
            print_json({"data": jobs, "count": count})
            return
        if not jobs:
            cli.out.print("No jobs" + (f" in state {state}." if state else "."))
            return
        cli.out.print(jobs_table(jobs))
        if count > len(jobs):
            cli.out.print(f"{len(jobs)} of {count} jobs; --all for every one")


def watch(
    job: Annotated[int, typer.Argument(help="The job id.")],
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Follow a job live to its end; exits by its final state."""
    with session(url, token, as_json) as cli:
        final = watch_job(cli, job, timeout)
    raise typer.Exit(exit_for(final))


def logs(
    job: Annotated[int, typer.Argument(help="The job id.")],
    follow: Annotated[bool, typer.Option("-f", "--follow", help="Until the job ends.")] = False,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """The job runner's log lines (-f: follow them until the job ends, then exit by its
    state). The policy's own output is the artifacts user_stdout.txt/user_stderr.txt."""
    with session(url, token, as_json) as cli:
        lines: list[dict[str, Any]] = []
        final_state: str | None = None
        for event in cli.client.events(job, follow=follow):
            if event.kind == "end":
                final_state = str(event.data.get("state"))
                continue
            if event.kind != "log":
                continue
            entry = {"id": event.id, "created_at": event.created_at, "line": event.data["line"]}
            if as_json and follow:
                print_json_line(entry)
            elif as_json:
                lines.append(entry)
            else:
                stamp = event.created_at.strftime("%H:%M:%S") if event.created_at else ""
                cli.out.print(f"[dim]{stamp}[/dim] {escape(str(entry['line']))}")
        if as_json and not follow:
            print_json(lines)
    if follow and final_state is not None:
        raise typer.Exit(exit_for_state(final_state))


def results(
    target: Annotated[str, typer.Argument(help="A job id (42) or an evaluation (e7).")],
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Per-episode success, transient success, return and lateness, the aggregate beneath,
    then the policy's latency against the task's budget (for an evaluation: each robot,
    and mean ± std across robots)."""
    kind, number = parse_target(target)
    with session(url, token, as_json) as cli:
        if kind == "evaluation":
            evaluation = cli.client.get_evaluation(number)
            if as_json:
                print_json(evaluation)
            else:
                cli.out.print(evaluation_table(evaluation))
            return
        job = cli.client.get_job(number)
        if not job.is_finished:
            if as_json:
                print_json({"job": job, "results": None})
            else:
                cli.out.print(
                    f"job {job.id} is {state_text(job.state)}; it has no results yet "
                    f"(trifinger-submit watch {job.id})"
                )
            return
        document = show_job_results(cli, job)
        if not as_json and document is not None:
            cli.out.print(latency_summary(document))
        if as_json:
            print_json({"job": job, "results": document})
        elif job.error:
            cli.out.print(f"job {job.id} {state_text(job.state)}: [red]{escape(job.error)}[/red]")
        elif document is None and not job.results:
            cli.out.print(f"job {job.id} {state_text(job.state)} without results")
    raise typer.Exit(exit_for(job))


def cancel(
    job: Annotated[int, typer.Argument(help="The job id.")],
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Cancel a job: a queued one at once, a running one safely at its next heartbeat."""
    with session(url, token, as_json) as cli:
        found = cli.client.cancel_job(job)
        if as_json:
            print_json(found)
        elif found.state == JobStatus.CANCELLED:
            cli.out.print(f"job {job} cancelled")
        else:
            cli.out.print(
                f"cancel requested: job {job} ({found.state}) stops at the robot's next "
                f"heartbeat; trifinger-submit watch {job}"
            )
