"""Following a job to its end: the live view on a terminal (queue position, episode and
step bars), NDJSON events with ``--json``, else one line per state change and episode."""

from __future__ import annotations

import contextlib
import threading
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.text import Text

from trifinger_cluster.policy_interface.protocol.names import FINAL_STATES, JobStatus

from .api import ApiError, Job, JobEvent, ServerUnreachable, TrifingerClient
from .cli_common import Cli, print_json_line
from .cli_format import attempt_text, episodes_table, fmt, job_where, state_text, video_text
from .exit_codes import ExitCode, exit_for_state
from .terminal_text import escape


def _episode_line(summary: dict[str, Any], n_episodes: int) -> str:
    index = int(summary.get("episode_index", 0)) + 1
    success = "[green]success[/green]" if summary.get("success") else "[red]no success[/red]"
    transient = "yes" if summary.get("transient_success") else "no"
    end = summary.get("end", "completed")
    tail = "" if end == "completed" else f", ended {escape(str(end))}"
    return (
        f"episode {index}/{n_episodes}: {success} (transient {transient}), "
        f"return {fmt(summary.get('return'))}, late steps {fmt(summary.get('late_steps'))}"
        f"{tail}"
    )


class JobView:
    """The live view of one job: queue position while queued, then bars over episodes and
    the current episode's steps, its return, and a line per finished episode."""

    def __init__(self, job: Job, console: Console, live: bool) -> None:
        self.job = job
        self.console = console
        self.live = live
        self.state = job.state
        self.robot = job.robot
        self.queue_position = job.queue_position
        self.waiting_reason = job.waiting_reason
        self.episode_return: float | None = None
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
        )
        n = job.progress.n_episodes or job.n_episodes
        self.episodes: TaskID = self.progress.add_task("episodes", total=n)
        length = job.progress.episode_length or job.episode_length or 1
        self.steps: TaskID = self.progress.add_task("steps   ", total=length)
        self.n_episodes = n
        done = job.progress.episode - 1 if job.progress.step < length else job.progress.episode
        self.progress.update(self.episodes, completed=max(done, 0))
        self.progress.update(self.steps, completed=job.progress.step)

    def header(self) -> Text:
        line = Text.from_markup(
            f"[bold]job {self.job.id}[/bold] · {self.job.task} · {escape(job_where(self.job))}"
        )
        state = Text.from_markup(f"\nstate: {state_text(self.state)}")
        if self.state == JobStatus.QUEUED and self.waiting_reason:
            state.append(f" — {self.waiting_reason}")
        elif self.state == JobStatus.QUEUED:
            where = f"position {self.queue_position}" if self.queue_position else "waiting"
            state.append(f" — {where} in the queue")
        elif self.robot:
            state.append(f" on {self.robot}")
        if self.episode_return is not None and self.state != JobStatus.QUEUED:
            state.append(f" · episode return {self.episode_return:.3f}")
        return line + state

    def __rich__(self) -> Group:
        if self.state == JobStatus.QUEUED:
            return Group(self.header())
        return Group(self.header(), self.progress)

    def note(self, message: str) -> None:
        self.console.print(message)

    def on_queue(self, job: Job) -> None:
        """What the queue poller learned about the queued job."""
        self.queue_position = job.queue_position
        if job.waiting_reason != self.waiting_reason and not self.live and job.waiting_reason:
            self.note(f"[yellow]{escape(job.waiting_reason)}[/yellow]")  # the live view has it
        self.waiting_reason = job.waiting_reason

    def on_event(self, event: JobEvent) -> None:
        data = event.data
        if event.kind == "state":
            self.state = str(data.get("to", self.state))
            self.robot = data.get("robot", self.robot)
            if self.state != JobStatus.QUEUED:
                self.waiting_reason = None
            reason = data.get("reason")
            attempt = int(data.get("attempt") or 1)
            if not self.live or self.state in FINAL_STATES or reason:
                # the attempt is worth saying once there is (or is about to be) a second
                label = (
                    f" (attempt {attempt})"
                    if attempt > 1 or self.state == JobStatus.HOST_ERROR
                    else ""
                )
                tail = f": {escape(str(reason))}" if reason else ""
                self.note(f"state {state_text(self.state)}{label}{tail}")
        elif event.kind == "progress":
            length = int(data.get("episode_length") or 1)
            episode = int(data.get("episode") or 1)
            step = int(data.get("step") or 0)
            ret = data.get("episode_return")
            self.episode_return = float(ret) if isinstance(ret, int | float) else None
            self.progress.update(self.steps, total=length, completed=step)
            summary = data.get("summary")
            if isinstance(summary, dict):
                self.progress.update(self.episodes, completed=episode)
                self.note(_episode_line(summary, self.n_episodes))
            else:
                self.progress.update(self.episodes, completed=episode - 1)


#: Seconds between the queue poller's looks at a queued job.
QUEUE_POLL_S = 2.0


def _queue_poller(cli: Cli, view: JobView, stop: threading.Event) -> threading.Thread | None:
    """While the job is queued the stream has nothing to say about its place in the queue
    or what it waits for: ask every 2 s (on a client of its own) whenever it is queued,
    also again after a retry, until the watch ends."""
    if cli.config is None:
        return None
    config = cli.config

    def run() -> None:
        with TrifingerClient(config.url, config.token) as client:
            while not stop.wait(QUEUE_POLL_S):
                if view.state != JobStatus.QUEUED:
                    continue
                with contextlib.suppress(ApiError, ServerUnreachable):
                    job = client.get_job(view.job.id)
                    if view.state == JobStatus.QUEUED:
                        view.on_queue(job)

    thread = threading.Thread(target=run, name="queue-position", daemon=True)
    thread.start()
    return thread


def watch_job(cli: Cli, job_id: int, timeout: float | None, announce_page: bool = True) -> Job:
    """Follow a job to its end: a live view on a terminal, NDJSON events with --json,
    else one line per state change and finished episode. ``announce_page``: first say
    where the job's page is (``submit`` has said so already)."""
    job = cli.client.get_job(job_id)
    if announce_page:
        cli.info(f"job page: {escape(cli.client.job_page_url(job_id))}", soft_wrap=True)
    if cli.as_json:
        final = cli.client.wait(job_id, print_json_line, timeout=timeout)
        print_json_line({"kind": "job", "data": final})
        return final
    console = cli.out
    live = console.is_terminal
    view = JobView(job, console, live)
    if not live:
        where = (
            f"position {job.queue_position}" if job.state == JobStatus.QUEUED else job.robot or "-"
        )
        console.print(
            f"job {job.id}: {state_text(job.state)} ({escape(job.waiting_reason or where)})"
        )
    stop = threading.Event()
    poller = _queue_poller(cli, view, stop)
    try:
        if live:
            with Live(view, console=console, refresh_per_second=8, transient=False):
                final = cli.client.wait(job_id, view.on_event, timeout=timeout)
        else:
            final = cli.client.wait(job_id, view.on_event, timeout=timeout)
    finally:
        stop.set()
        if poller is not None:
            poller.join(5)
    console.print(f"job {final.id} {state_text(final.state)}")
    if len(final.attempts) > 1:
        for attempt in final.attempts:
            console.print(f"  attempt {attempt.attempt}: {attempt_text(attempt)}")
    if final.error:
        console.print(f"[red]{escape(final.error)}[/red]")
    if final.is_finished:
        console.print(f"videos: {video_text(final)}")
    return final


def exit_for(job: Job) -> ExitCode:
    return exit_for_state(job.state)


def show_job_results(cli: Cli, job: Job) -> dict[str, Any] | None:
    document = None
    names = {a.name for a in cli.client.list_artifacts(job.id)} if job.is_finished else set()
    if "results.json" in names:
        document = cli.client.results(job.id)
    if not cli.as_json and (document or job.results):
        cli.out.print(episodes_table(job, document))
    return document
