"""``trifinger-submit``: submit policies to the TriFinger cluster, watch them, get results.

    trifinger-submit login --url https://cluster.example.org
    trifinger-submit submit --wait            # from the policy's git checkout
    trifinger-submit results 42
    trifinger-submit download 42 --only episodes.hdf5

Every command takes ``--json`` (one JSON document on stdout; ``watch`` and ``logs -f``
write one JSON object per line) and ``--url``/``--token`` (else ``TRIFINGER_URL`` /
``TRIFINGER_TOKEN``, else the file ``login`` writes; see ``config.py``).

Exit codes: 0 success; 1 the job failed (or a download did not verify); 2 usage error,
also a request the server refused (not found, invalid, quota, conflict); 3 the server is
unreachable or refused the token; 4 the job timed out or was cancelled, or ``--timeout``
passed first.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from pydantic import BaseModel
from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.progress import (
    BarColumn,
    DownloadColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TransferSpeedColumn,
)
from rich.table import Table
from rich.text import Text

from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)

from .api import (
    ACTIVE_STATES,
    FINAL_STATES,
    ApiError,
    Attempt,
    ChecksumMismatch,
    Evaluation,
    Job,
    JobEvent,
    ServerUnreachable,
    TrifingerClient,
    WaitTimeout,
)
from .config import LOGIN_HINT, ClientConfig, ConfigError, load_config, resolve, save_config
from .git_checkout import (
    CheckoutError,
    commit_on_remote,
    committed_experiment_config,
    inspect_checkout,
    push_command,
    resolve_commit,
)

EXIT_OK = 0
EXIT_JOB_FAILED = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3
EXIT_STOPPED = 4

#: The exit code a finished job's state means.
STATE_EXIT = {"succeeded": EXIT_OK, "failed": EXIT_JOB_FAILED}
STATE_EXIT.update({"cancelled": EXIT_STOPPED, "timed_out": EXIT_STOPPED})

app = typer.Typer(
    name="trifinger-submit",
    help="Submit policies to the TriFinger robot cluster, watch them live, get results.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

UrlOption = Annotated[
    str | None,
    typer.Option(
        "--url", help="Server URL (else TRIFINGER_URL, else `login`'s config).", show_default=False
    ),
]
TokenOption = Annotated[
    str | None,
    typer.Option(
        "--token",
        help="API token (else TRIFINGER_TOKEN, else `login`'s config).",
        show_default=False,
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Machine-readable output on stdout.")]
TimeoutOption = Annotated[
    float | None,
    typer.Option(
        "--timeout",
        help="Give up waiting this many seconds after the command started, for all the jobs "
        "it watches together (exit 4).",
        show_default=False,
    ),
]


def _deadline(timeout: float | None) -> float | None:
    """The monotonic time a command's ``--timeout`` runs out (None: never)."""
    return None if timeout is None else time.monotonic() + timeout


def _remaining(deadline: float | None) -> float | None:
    return None if deadline is None else max(0.0, deadline - time.monotonic())


@contextlib.contextmanager
def _command_timeout(timeout: float | None) -> Iterator[None]:
    """A wait that ran out names the command's ``--timeout``, not the rest of it that was
    left for the job it was watching last."""
    try:
        yield
    except WaitTimeout as error:
        raise WaitTimeout(error.job_id, timeout or 0.0) from None


def _out() -> Console:
    return Console(highlight=False, soft_wrap=False)


def _err() -> Console:
    return Console(stderr=True, highlight=False)


def _dump(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, list):
        return [_dump(v) for v in value]
    if isinstance(value, dict):
        return {k: _dump(v) for k, v in value.items()}
    if isinstance(value, datetime):
        return value.isoformat()
    return value


def _print_json(value: Any) -> None:
    sys.stdout.write(json.dumps(_dump(value), indent=2, default=str) + "\n")
    sys.stdout.flush()


def _print_json_line(value: Any) -> None:
    sys.stdout.write(json.dumps(_dump(value), default=str) + "\n")
    sys.stdout.flush()


class Cli:
    """One command's run: its output mode, configuration and client."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json
        self.out = _out()
        self.err = _err()
        self.config: ClientConfig | None = None
        self._client: TrifingerClient | None = None

    @property
    def client(self) -> TrifingerClient:
        assert self._client is not None
        return self._client

    def warn(self, message: str) -> None:
        self.err.print(f"[yellow]warning:[/yellow] {escape(message)}")

    def info(self, message: str) -> None:
        """A human note: on stderr in --json mode, so stdout stays one document."""
        (self.err if self.as_json else self.out).print(message)

    def fail(self, code: int, message: str, hint: str | None = None, **extra: Any) -> NoReturn:
        if self.as_json:
            _print_json({"error": {"exit_code": code, "message": message, "hint": hint, **extra}})
        self.err.print(f"[red]error:[/red] {escape(message)}")
        if hint:
            self.err.print(escape(hint))
        raise typer.Exit(code)

    # -- turning failures into messages a person can act on -------------------------
    def api_error(self, error: ApiError) -> NoReturn:
        detail = _detail_text(error.detail)
        source = self.config.token_source if self.config else None
        status = error.status_code
        if status == 401:
            if source is None:
                message = "no API token: the server needs one"
            else:
                message = f"the server rejected the token from {source} ({detail})"
            self.fail(EXIT_UNREACHABLE, message, LOGIN_HINT, status=status)
        if status == 403:
            self.fail(EXIT_UNREACHABLE, f"not allowed: {detail}", LOGIN_HINT, status=status)
        if status == 429:
            running = self._active_jobs()
            hint = "your jobs now: " + running if running else None
            self.fail(EXIT_USAGE, f"quota exceeded: {detail}", hint, status=status)
        if status == 422:
            allowed = re.search(r"allowed hosts: (.+)$", detail)
            hint = None
            if allowed:
                hint = (
                    f"the cluster fetches only from {allowed.group(1)}; push the repository "
                    "there and submit that URL (--repo https://...)"
                )
            self.fail(EXIT_USAGE, f"refused: {detail}", hint, status=status)
        if status >= 500:
            self.fail(EXIT_UNREACHABLE, f"server error {status}: {detail}", status=status)
        self.fail(EXIT_USAGE, detail, status=status)

    def _active_jobs(self) -> str:
        try:
            jobs = [
                j
                for state in ("queued", *sorted(ACTIVE_STATES))
                for j in self.client.list_jobs(state=state, limit=50).data
            ]
        except ApiError:
            return ""
        return ", ".join(f"{j.id} ({j.state})" for j in sorted(jobs, key=lambda j: j.id))


def _detail_text(detail: Any) -> str:
    """The server's ``detail``: a message, or FastAPI's list of validation errors."""
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict):
                where = ".".join(str(p) for p in item.get("loc", []) if p != "body")
                parts.append(f"{where}: {item.get('msg', item)}" if where else str(item.get("msg")))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail)


@contextlib.contextmanager
def session(
    url: str | None, token: str | None, as_json: bool, connect: bool = True
) -> Iterator[Cli]:
    """A command's run with every expected failure turned into its message and exit code."""
    cli = Cli(as_json)
    try:
        if connect:
            cli.config = resolve(url, token)
            cli._client = TrifingerClient(cli.config.url, cli.config.token)
        yield cli
    except ConfigError as error:
        cli.fail(EXIT_USAGE, str(error))
    except ServerUnreachable as error:
        source = cli.config.url_source if cli.config else "--url"
        cli.fail(
            EXIT_UNREACHABLE,
            f"cannot reach the server at {error.url} ({error.cause})",
            f"the URL came from {source}; check it, or that the server is up",
            url=error.url,
        )
    except ApiError as error:
        cli.api_error(error)
    except WaitTimeout as error:
        cli.fail(EXIT_STOPPED, f"{error}; it keeps running (trifinger-submit watch {error.job_id})")
    except ChecksumMismatch as error:
        cli.fail(EXIT_JOB_FAILED, str(error))
    except (CheckoutError, ExperimentConfigError) as error:
        cli.fail(EXIT_USAGE, str(error))
    finally:
        if cli._client is not None:
            cli._client.close()


# -- formatting ------------------------------------------------------------------------


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _yes_no(value: Any) -> str:
    if value is None:
        return "-"
    return "[green]yes[/green]" if value else "no"


def _mean_std(summary: Any, digits: int = 3) -> str:
    if not isinstance(summary, dict) or summary.get("mean") is None:
        return "-"
    mean, std = float(summary["mean"]), summary.get("std")
    return f"{mean:.{digits}f} ± {float(std or 0.0):.{digits}f}"


_STATE_STYLE = {
    "succeeded": "green",
    "failed": "red",
    "cancelled": "yellow",
    "timed_out": "yellow",
    "host_error": "magenta",
    "running": "cyan",
}


def _state(state: str) -> str:
    style = _STATE_STYLE.get(state)
    return f"[{style}]{state}[/{style}]" if style else state


def _where(job: Job) -> str:
    commit = (job.commit or job.ref)[:8]
    return f"{job.repository}@{commit}"


def _jobs_table(jobs: list[Job]) -> Table:
    table = Table(show_edge=False, header_style="bold")
    for column in ("ID", "State", "Task", "Repository @ commit", "Robot", "Progress", "Created"):
        table.add_column(column, no_wrap=column in ("ID", "State"))
    for job in jobs:
        if job.waiting_reason:
            progress = f"waiting for {job.requested_robot}"
        elif job.state == "queued":
            progress = f"position {job.queue_position}" if job.queue_position else "queued"
        else:
            p = job.progress
            progress = f"ep {p.episode}/{p.n_episodes}, step {p.step}/{p.episode_length}"
        table.add_row(
            str(job.id),
            _state(job.state),
            job.task,
            escape(_where(job)),
            job.robot or job.requested_robot or "-",
            progress,
            job.created_at.strftime("%Y-%m-%d %H:%M"),
        )
    return table


def _runs_on(job: Job) -> str:
    return f"- (runs on {job.requested_robot})" if job.requested_robot else "-"


def _attempt_text(attempt: Attempt) -> str:
    """One attempt: where it ran, how it ended and why (the text of a status row)."""
    text = f"{attempt.robot or '-'}: {_state(attempt.state)}"
    return text + (f": {escape(attempt.error)}" if attempt.error else "")


def _job_detail(job: Job) -> Table:
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    p = job.progress
    rows: list[tuple[str, str]] = [
        ("job", str(job.id)),
        ("state", _state(job.state)),
        ("task", f"{job.task}, {job.n_episodes} episode(s), clock {job.clock}"),
        ("repository", escape(job.repository)),
        ("ref", escape(job.ref) + (f" (commit {job.commit})" if job.commit else "")),
        ("robot", job.robot or _runs_on(job)),
    ]
    if job.state == "queued":
        rows.append(("queue position", str(job.queue_position or "-")))
        if job.waiting_reason:
            rows.append(("waiting", f"[yellow]{escape(job.waiting_reason)}[/yellow]"))
    else:
        rows.append(
            ("progress", f"episode {p.episode}/{p.n_episodes}, step {p.step}/{p.episode_length}")
        )
    if len(job.attempts) > 1:
        rows.extend((f"attempt {a.attempt}", _attempt_text(a)) for a in job.attempts)
    if job.error:
        rows.append(("error", f"[red]{escape(job.error)}[/red]"))
    if job.results:
        rows.append(("success", _mean_std(job.results.get("success"))))
        rows.append(("return", _mean_std(job.results.get("return"))))
    rows.append(("created", job.created_at.isoformat(timespec="seconds")))
    if job.finished_at:
        rows.append(("finished", job.finished_at.isoformat(timespec="seconds")))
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
            _yes_no(episode.get("success")),
            _yes_no(episode.get("transient_success")),
            _fmt(episode.get("return")),
            _fmt(episode.get("late_steps")),
            escape(str(episode.get("end", "-"))),
        )
    aggregate = (document or {}).get("aggregate") or job.results or {}
    if aggregate:
        table.add_section()
        table.add_row(
            "mean ± std",
            _mean_std(aggregate.get("success"), 2),
            _mean_std(aggregate.get("transient_success"), 2),
            _mean_std(aggregate.get("return")),
            _fmt(aggregate.get("late_steps")),
            f"{aggregate.get('n_completed', '-')}/{aggregate.get('n_episodes', '-')} completed",
        )
    return table


_TRIAL_STYLE = {"succeeded": "green", "failed": "red", "missing": "red", "waiting": "yellow"}


def _trial_status(status: str) -> str:
    style = _TRIAL_STYLE.get(status)
    return f"[{style}]{status}[/{style}]" if style else status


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
        counted = trial.status == "succeeded"
        table.add_row(
            trial.robot,
            str(trial.job_id),
            _trial_status(trial.status),
            _mean_std(results.get("success"), 2) if counted else "-",
            _mean_std(results.get("transient_success"), 2) if counted else "-",
            _mean_std(results.get("return")) if counted else "-",
            _fmt(results.get("late_steps")) if counted else "-",
        )
    table.add_section()
    agg = {k: v.model_dump() for k, v in evaluation.aggregate.items()}
    table.add_row(
        "across robots",
        "",
        evaluation.state,
        _mean_std(agg.get("success"), 2),
        _mean_std(agg.get("transient_success"), 2),
        _mean_std(agg.get("return")),
        "",
    )
    notes = [Text(f"mean ± std {evaluation.aggregate_scope}")]
    for trial in evaluation.trials:
        if trial.status != "succeeded" and trial.reason:
            status = _trial_status(trial.status)
            notes.append(
                Text.from_markup(f"{escape(trial.robot)} ({status}): {escape(trial.reason)}")
            )
    return Group(table, *notes)


# -- watching ------------------------------------------------------------------------------


def _episode_line(summary: dict[str, Any], n_episodes: int) -> str:
    index = int(summary.get("episode_index", 0)) + 1
    success = "[green]success[/green]" if summary.get("success") else "[red]no success[/red]"
    transient = "yes" if summary.get("transient_success") else "no"
    end = summary.get("end", "completed")
    tail = "" if end == "completed" else f", ended {escape(str(end))}"
    return (
        f"episode {index}/{n_episodes}: {success} (transient {transient}), "
        f"return {_fmt(summary.get('return'))}, late steps {_fmt(summary.get('late_steps'))}"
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
            f"[bold]job {self.job.id}[/bold] · {self.job.task} · {escape(_where(self.job))}"
        )
        state = Text.from_markup(f"\nstate: {_state(self.state)}")
        if self.state == "queued" and self.waiting_reason:
            state.append(f" — {self.waiting_reason}")
        elif self.state == "queued":
            where = f"position {self.queue_position}" if self.queue_position else "waiting"
            state.append(f" — {where} in the queue")
        elif self.robot:
            state.append(f" on {self.robot}")
        if self.episode_return is not None and self.state != "queued":
            state.append(f" · episode return {self.episode_return:.3f}")
        return line + state

    def __rich__(self) -> Group:
        if self.state == "queued":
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
            if self.state != "queued":
                self.waiting_reason = None
            reason = data.get("reason")
            attempt = int(data.get("attempt") or 1)
            if not self.live or self.state in FINAL_STATES or reason:
                # the attempt is worth saying once there is (or is about to be) a second
                label = f" (attempt {attempt})" if attempt > 1 or self.state == "host_error" else ""
                tail = f": {escape(str(reason))}" if reason else ""
                self.note(f"state {_state(self.state)}{label}{tail}")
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
                if view.state != "queued":
                    continue
                with contextlib.suppress(ApiError, ServerUnreachable):
                    job = client.get_job(view.job.id)
                    if view.state == "queued":
                        view.on_queue(job)

    thread = threading.Thread(target=run, name="queue-position", daemon=True)
    thread.start()
    return thread


def watch_job(cli: Cli, job_id: int, timeout: float | None) -> Job:
    """Follow a job to its end: a live view on a terminal, NDJSON events with --json,
    else one line per state change and finished episode."""
    job = cli.client.get_job(job_id)
    if cli.as_json:
        final = cli.client.wait(job_id, _print_json_line, timeout=timeout)
        _print_json_line({"kind": "job", "data": final})
        return final
    console = cli.out
    live = console.is_terminal
    view = JobView(job, console, live)
    if not live:
        where = f"position {job.queue_position}" if job.state == "queued" else job.robot or "-"
        console.print(f"job {job.id}: {_state(job.state)} ({escape(job.waiting_reason or where)})")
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
    console.print(f"job {final.id} {_state(final.state)}")
    if len(final.attempts) > 1:
        for attempt in final.attempts:
            console.print(f"  attempt {attempt.attempt}: {_attempt_text(attempt)}")
    if final.error:
        console.print(f"[red]{escape(final.error)}[/red]")
    return final


def _exit_for(job: Job) -> int:
    return STATE_EXIT.get(job.state, EXIT_OK)


# -- the commands -------------------------------------------------------------------------


@app.command()
def login(
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Store the server URL and your token (0600) after checking them with the server."""
    with session(url, token, as_json, connect=False) as cli:
        stored = load_config()
        url = url or os.environ.get("TRIFINGER_URL") or stored.url
        if not url:
            url = typer.prompt("Server URL", err=True)
        if not token:
            token = typer.prompt("API token (from your cluster admin)", hide_input=True, err=True)
        assert url is not None and token is not None
        cli.config = ClientConfig(url.rstrip("/"), token, "--url", "the token given to login")
        cli._client = TrifingerClient(url, token)
        cli.client.list_jobs(limit=1)  # 401 for a bad token, unreachable for a bad URL
        path = save_config(url.rstrip("/"), token)
        if as_json:
            _print_json({"url": url.rstrip("/"), "config": str(path)})
        else:
            cli.out.print(f"Logged in to {escape(url)}; saved to {escape(str(path))} (mode 0600)")


def _parse_target(target: str) -> tuple[str, int]:
    match = re.fullmatch(r"(?:(e|eval|evaluation)[:/-]?)?(\d+)", target.strip(), re.IGNORECASE)
    if not match:
        raise typer.BadParameter(f"{target!r}: give a job id (42) or an evaluation (e7)")
    return ("evaluation" if match.group(1) else "job"), int(match.group(2))


@app.command()
def submit(
    path: Annotated[
        Path | None,
        typer.Argument(
            help="The policy's git checkout (default: the current folder).", show_default=False
        ),
    ] = None,
    repo: Annotated[
        str | None,
        typer.Option(
            "--repo",
            help="Repository URL, instead of a local checkout's remote.",
            show_default=False,
        ),
    ] = None,
    ref: Annotated[
        str | None,
        typer.Option(
            "--ref",
            help="Branch, tag or commit (default: the checkout's commit).",
            show_default=False,
        ),
    ] = None,
    task: Annotated[
        str | None,
        typer.Option(
            "--task", help="push or lift (default: trifinger.toml's task).", show_default=False
        ),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            "--episodes",
            min=1,
            max=100,
            show_default=False,
            help="Episodes (default: the task's). Not with --robots: an evaluation runs each "
            "robot's fixed goals, one episode per goal.",
        ),
    ] = None,
    episode_length: Annotated[
        int | None,
        typer.Option(
            "--episode-length",
            min=1,
            max=1500,
            show_default=False,
            help="Steps per episode (short test runs).",
        ),
    ] = None,
    clock: Annotated[
        str, typer.Option("--clock", help="realtime, or fast (simulated robots only).")
    ] = "realtime",
    robots: Annotated[
        int | None,
        typer.Option(
            "--robots",
            min=1,
            max=32,
            show_default=False,
            help="Run as an evaluation on K robots, each with its fixed goals (so --episodes "
            "and --robot are refused); mean ± std across the robots whose trial succeeded.",
        ),
    ] = None,
    robot: Annotated[
        str | None, typer.Option("--robot", help="Run on this robot.", show_default=False)
    ] = None,
    remote: Annotated[str, typer.Option("--remote", help="The checkout's git remote.")] = "origin",
    allow_dirty: Annotated[
        bool,
        typer.Option(
            "--allow-dirty",
            help="Submit the checkout's commit although its working tree has uncommitted "
            "changes (the cluster runs the commit), without the warning.",
        ),
    ] = False,
    wait: Annotated[
        bool, typer.Option("--wait", help="Watch it to the end; exit by its state.")
    ] = False,
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Submit a job (or an evaluation, --robots K) from a local checkout or a URL.

    An evaluation runs each robot's fixed goals, so it refuses --episodes and --robot."""
    deadline = _deadline(timeout)
    if task is not None and task not in ("push", "lift"):
        raise typer.BadParameter("--task must be push or lift", param_hint="--task")
    if clock not in ("realtime", "fast"):
        raise typer.BadParameter("--clock must be realtime or fast", param_hint="--clock")
    if robots is not None and (episodes is not None or robot is not None):
        raise typer.BadParameter(
            "an evaluation runs each robot's fixed goals (one episode per goal, on the robots "
            "the cluster picks); drop --episodes/--robot, or drop --robots"
        )
    with session(url, token, as_json) as cli:
        if repo is not None:
            if ref is None:
                cli.fail(EXIT_USAGE, "--repo needs --ref (a branch, tag or commit)")
            repository, submit_ref = repo, ref
            if task is None:
                cli.fail(EXIT_USAGE, "--repo needs --task push|lift (there is no local checkout)")
            chosen_task = task
            commit = None
        else:
            checkout = inspect_checkout(path or Path("."), remote)
            commit = checkout.commit if ref is None else resolve_commit(checkout.root, ref)
            submit_ref = checkout.commit if ref is None else ref
            repository = checkout.submit_url
            if checkout.submit_url != checkout.remote_url:
                cli.info(
                    f"repository: {escape(checkout.submit_url)} "
                    f"(the cluster fetches over https; remote {remote} is "
                    f"{escape(checkout.remote_url)})"
                )
            if checkout.dirty and not allow_dirty:
                shown = ", ".join(checkout.dirty[:5]) + (" ..." if len(checkout.dirty) > 5 else "")
                cli.warn(
                    f"the working tree has uncommitted changes ({shown}); the cluster runs "
                    f"commit {(commit or submit_ref)[:8]}, not your working tree. To run the "
                    "changes, commit and push them and submit again; to run the commit as it "
                    "is, pass --allow-dirty"
                )
            if commit is None:
                cli.warn(f"{ref!r} is not a commit in this checkout; sending it unchecked")
                if task is None:
                    cli.fail(EXIT_USAGE, f"pass --task push|lift ({ref!r} is not checked out)")
                chosen_task = task
            else:
                if not commit_on_remote(checkout, commit):
                    command = push_command(checkout)
                    cli.fail(
                        EXIT_USAGE,
                        f"commit {commit[:8]} is not on {remote} ({checkout.remote_url}); the "
                        "cluster cannot fetch it",
                        f"push it first:\n  {command}",
                        push_command=command,
                    )
                config = committed_experiment_config(checkout.root, commit)
                chosen_task = config.resolve_task(task).name.value
        if robots is not None:
            evaluation = cli.client.submit_evaluation(
                repository,
                submit_ref,
                chosen_task,  # type: ignore[arg-type]
                n_robots=robots,
                episode_length=episode_length,
                clock=clock,  # type: ignore[arg-type]
            )
            _after_evaluation(cli, evaluation, wait, deadline, timeout)
            return
        submitted = cli.client.submit_job(
            repository,
            submit_ref,
            chosen_task,  # type: ignore[arg-type]
            n_episodes=episodes,
            robot=robot,
            episode_length=episode_length,
            clock=clock,  # type: ignore[arg-type]
        )
        document: dict[str, Any] = {
            **submitted.model_dump(mode="json"),
            "repository": repository,
            "ref": submit_ref,
            "commit": commit,
            "task": chosen_task,
        }
        if not as_json:
            cli.out.print(
                f"Submitted job [bold]{submitted.id}[/bold] ({chosen_task}, "
                f"{escape(repository)} @ {escape(submit_ref[:12])}): {submitted.state}, "
                f"position {submitted.queue_position} in the queue"
            )
        if not wait:
            if as_json:
                _print_json(document)
            else:
                cli.out.print(f"  follow it: trifinger-submit watch {submitted.id}")
            return
        with _command_timeout(timeout):
            if as_json:
                final = cli.client.wait(submitted.id, timeout=_remaining(deadline))
                _print_json({**document, "job": final})
            else:
                final = watch_job(cli, submitted.id, _remaining(deadline))
                _show_job_results(cli, final)
    raise typer.Exit(_exit_for(final))


def _after_evaluation(
    cli: Cli, evaluation: Evaluation, wait: bool, deadline: float | None, timeout: float | None
) -> None:
    """After submitting an evaluation: its jobs, or (``--wait``) each job watched in turn
    until the one ``deadline`` of the command, then every robot's trial."""
    if not cli.as_json:
        jobs = ", ".join(str(j.id) for j in evaluation.jobs)
        cli.out.print(
            f"Submitted evaluation [bold]e{evaluation.id}[/bold] on {evaluation.n_robots} "
            f"robot(s): jobs {jobs}"
        )
    if not wait:
        if cli.as_json:
            _print_json({"evaluation": evaluation})
        else:
            cli.out.print(f"  results: trifinger-submit results e{evaluation.id}")
        return
    with _command_timeout(timeout):
        if cli.as_json:
            final = cli.client.wait_evaluation(evaluation.id, timeout=_remaining(deadline))
            _print_json({"evaluation": final})
        else:
            try:
                for job in evaluation.jobs:
                    watch_job(cli, job.id, _remaining(deadline))
            except WaitTimeout:
                # where each trial stands, before the message that the time ran out
                cli.out.print(evaluation_table(cli.client.get_evaluation(evaluation.id)))
                raise
            final = cli.client.get_evaluation(evaluation.id)
            cli.out.print(evaluation_table(final))
    codes = [_exit_for(j) for j in final.jobs]
    raise typer.Exit(max(codes) if codes else EXIT_OK)


def _show_job_results(cli: Cli, job: Job) -> dict[str, Any] | None:
    document = None
    names = {a.name for a in cli.client.list_artifacts(job.id)} if job.is_finished else set()
    if "results.json" in names:
        document = cli.client.results(job.id)
    if not cli.as_json and (document or job.results):
        cli.out.print(episodes_table(job, document))
    return document


@app.command()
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
                _print_json(found)
            else:
                cli.out.print(_job_detail(found))
            return
        robots = cli.client.list_robots()
        active = [
            j for s in ("queued", *sorted(ACTIVE_STATES)) for j in cli.client.list_jobs(s).data
        ]
        active.sort(key=lambda j: j.id)
        if as_json:
            _print_json({"robots": robots, "jobs": active})
            return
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
        cli.out.print(table)
        if active:
            cli.out.print(_jobs_table(active))
        else:
            cli.out.print("You have no queued or running jobs.")


@app.command("list")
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
            _print_json({"data": jobs, "count": count})
            return
        if not jobs:
            cli.out.print("No jobs" + (f" in state {state}." if state else "."))
            return
        cli.out.print(_jobs_table(jobs))
        if count > len(jobs):
            cli.out.print(f"{len(jobs)} of {count} jobs; --all for every one")


@app.command()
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
    raise typer.Exit(_exit_for(final))


@app.command()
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
                _print_json_line(entry)
            elif as_json:
                lines.append(entry)
            else:
                stamp = event.created_at.strftime("%H:%M:%S") if event.created_at else ""
                cli.out.print(f"[dim]{stamp}[/dim] {escape(str(entry['line']))}")
        if as_json and not follow:
            _print_json(lines)
    if follow and final_state is not None:
        raise typer.Exit(STATE_EXIT.get(final_state, EXIT_OK))


@app.command()
def results(
    target: Annotated[str, typer.Argument(help="A job id (42) or an evaluation (e7).")],
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Per-episode success, transient success, return and lateness, the aggregate beneath
    (for an evaluation: each robot, and mean ± std across robots)."""
    kind, number = _parse_target(target)
    with session(url, token, as_json) as cli:
        if kind == "evaluation":
            evaluation = cli.client.get_evaluation(number)
            if as_json:
                _print_json(evaluation)
            else:
                cli.out.print(evaluation_table(evaluation))
            return
        job = cli.client.get_job(number)
        if not job.is_finished:
            if as_json:
                _print_json({"job": job, "results": None})
            else:
                cli.out.print(
                    f"job {job.id} is {_state(job.state)}; it has no results yet "
                    f"(trifinger-submit watch {job.id})"
                )
            return
        document = _show_job_results(cli, job)
        if as_json:
            _print_json({"job": job, "results": document})
        elif job.error:
            cli.out.print(f"job {job.id} {_state(job.state)}: [red]{escape(job.error)}[/red]")
        elif document is None and not job.results:
            cli.out.print(f"job {job.id} {_state(job.state)} without results")
    raise typer.Exit(_exit_for(job))


@app.command()
def download(
    job: Annotated[int, typer.Argument(help="The job id.")],
    to: Annotated[
        Path | None, typer.Option("--to", help="Folder (default: ./job-JOB).", show_default=False)
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option("--only", help="Only this file (repeatable).", show_default=False),
    ] = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Download the job's files with a progress bar; resumes, checks each sha256."""
    folder = to if to is not None else Path(f"job-{job}")
    with session(url, token, as_json) as cli:
        artifacts = cli.client.list_artifacts(job)
        if only:
            missing = sorted(set(only) - {a.name for a in artifacts})
            if missing:
                names = ", ".join(a.name for a in artifacts) or "none yet"
                cli.fail(EXIT_USAGE, f"job {job} has no file {', '.join(missing)}; it has: {names}")
            artifacts = [a for a in artifacts if a.name in only]
        if not artifacts:
            cli.fail(EXIT_USAGE, f"job {job} has no files yet (trifinger-submit status {job})")
        folder.mkdir(parents=True, exist_ok=True)
        done: list[dict[str, Any]] = []
        bars = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            console=cli.err if as_json else cli.out,
            disable=as_json or not cli.out.is_terminal,
        )
        with bars:
            for artifact in artifacts:
                bar = bars.add_task(artifact.name, total=artifact.size)

                def advance(n: int, total: int, bar: TaskID = bar) -> None:
                    bars.update(bar, completed=n, total=total)

                result = cli.client.download(
                    job, artifact.name, folder, advance, attempt=artifact.attempt
                )
                done.append(
                    {
                        "name": artifact.name,
                        "path": str(result.path),
                        "size": result.size,
                        "sha256": result.sha256,
                        "verified": True,
                        "resumed_from": result.resumed_from,
                        "skipped": result.skipped,
                    }
                )
                if not as_json:
                    note = (
                        " (already there)"
                        if result.skipped
                        else f" (resumed at {result.resumed_from} bytes)"
                        if result.resumed_from
                        else ""
                    )
                    bars.console.print(
                        f"[green]✓[/green] {escape(str(result.path))}  {result.size} bytes, "
                        f"sha256 verified{note}"
                    )
        if as_json:
            _print_json({"job": job, "folder": str(folder), "files": done})


@app.command()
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
            _print_json(found)
        elif found.state == "cancelled":
            cli.out.print(f"job {job} cancelled")
        else:
            cli.out.print(
                f"cancel requested: job {job} ({found.state}) stops at the robot's next "
                f"heartbeat; trifinger-submit watch {job}"
            )


def _worker_command() -> list[str] | None:
    """``trifinger-worker``: on PATH, or beside this Python (an unactivated venv)."""
    found = shutil.which("trifinger-worker")
    if found is None:
        beside = Path(sys.executable).parent / "trifinger-worker"
        found = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
    return None if found is None else [found]


@app.command()
def validate(
    path: Annotated[Path, typer.Argument(help="The policy's folder.")] = Path("."),
    task: Annotated[
        str | None, typer.Option("--task", help="push or lift.", show_default=False)
    ] = None,
    steps: Annotated[int, typer.Option("--steps", min=1, help="Simulated steps to run.")] = 20,
    keep: Annotated[
        bool,
        typer.Option(
            "--keep",
            help="Keep the validation's job folder (build log, user_stderr.txt, episodes.hdf5).",
        ),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Run the job runner's own checks locally (`trifinger-worker validate`): trifinger.toml,
    the sandboxed build, loading the policy, and a few steps on a simulated robot."""
    with session(None, None, as_json, connect=False) as cli:
        if not path.is_dir():
            cli.fail(EXIT_USAGE, f"{path} is not a directory; pass the policy's folder")
        load_experiment_config(path).resolve_task(task)  # the quick check, with its fix
        command = _worker_command()
        if command is None:
            cli.fail(
                EXIT_USAGE,
                "the local validator is the job runner's `trifinger-worker validate`, which is "
                "not installed here (trifinger.toml itself is fine)",
                "install the worker in this environment: pip install 'trifinger-cluster' "
                "(it brings the simulator and the sandbox)",
            )
        args = [*command, "validate", "--json", "--steps", str(steps), str(path)]
        if task:
            args[2:2] = ["--task", task]
        if keep:
            args[2:2] = ["--keep"]
        cli.info(f"[dim]running {escape(' '.join(args))}[/dim]")
        done = subprocess.run(args, capture_output=True, text=True, check=False)
        try:
            report = json.loads(done.stdout)
        except ValueError:
            cli.fail(
                EXIT_USAGE,
                f"trifinger-worker validate exited {done.returncode} without a report: "
                f"{(done.stderr or done.stdout).strip()[-2000:]}",
            )
        if as_json:
            _print_json(report)
        else:
            for check in report.get("checks", []):
                mark = "[green]ok[/green]  " if check.get("passed") else "[red]FAIL[/red]"
                cli.out.print(
                    f"{mark} {escape(str(check.get('name')))}: {escape(str(check.get('detail')))}"
                )
            verdict = (
                "[green]ready to submit[/green]"
                if report.get("passed")
                else ("[red]not ready[/red]")
            )
            cli.out.print(verdict)
            if report.get("kept_dir"):
                cli.out.print(f"the job's folder is kept: {escape(str(report['kept_dir']))}")
    raise typer.Exit(EXIT_OK if report.get("passed") else EXIT_JOB_FAILED)


def main() -> None:  # pragma: no cover - the console script calls app
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
