"""What every ``trifinger-submit`` (and operator ``trifinger-cluster``) command shares:
the common options, ``--version``, output in human or ``--json`` form, and the session
that turns every expected failure into its message and :class:`ExitCode`."""

from __future__ import annotations

import contextlib
import json
import re
import sys
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from pydantic import BaseModel
from rich.console import Console

from trifinger_cluster.policy_interface.experiment_config import ExperimentConfigError
from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, ClockMode, JobStatus

from .api import ChecksumMismatch, TrifingerClient, WaitTimeout
from .config import LOGIN_HINT, ClientConfig, ConfigError, resolve
from .exit_codes import EXIT_CODE_EPILOG, ExitCode
from .git_checkout import CheckoutError
from .http import ApiError, ServerUnreachable
from .terminal_text import escape

#: ``--episode-length``: steps per episode, for short drills (None: the task's)
EpisodeLengthOption = Annotated[
    int | None,
    typer.Option("--episode-length", min=1, help="Steps per episode (short drills)."),
]
#: ``--clock`` of a campaign or a collection
ClockOption = Annotated[ClockMode, typer.Option("--clock", help="realtime or fast.")]

Followed = TypeVar("Followed")
#: how often ``follow`` asks again
FOLLOW_POLL_S = 3.0

DISTRIBUTION = "trifinger-cluster"


def package_version() -> str:
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown"


def version_option(program: str) -> Callable[[bool], None]:
    """The callback of a ``--version`` option: print ``program VERSION`` and exit."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{program} {package_version()}")
            raise typer.Exit(ExitCode.OK)

    return show


def command_line_app(program: str, summary: str, **typer_options: Any) -> typer.Typer:
    """The root of one of the project's CLIs: its summary, the exit-code table as the
    epilog, shell completion and ``--version``, the same for all three commands."""
    app = typer.Typer(
        name=program,
        help=summary,
        epilog=EXIT_CODE_EPILOG,
        no_args_is_help=True,
        add_completion=True,
        **typer_options,
    )

    # the option as a default value, not Annotated: the callback closes over ``program``
    def main(
        version: bool = typer.Option(
            False,
            "--version",
            callback=version_option(program),
            is_eager=True,
            help="Print the version and exit.",
        ),
    ) -> None:
        del version

    main.__doc__ = summary
    app.callback()(main)
    return app


def examples(program: str, *lines: str, exit_codes: bool = True) -> str:
    """A command's help epilog: example command lines, then the exit-code table."""
    shown = "\b\nExamples:\n" + "\n".join(f"  {program} {line}" for line in lines)
    return f"{shown}\n\n{EXIT_CODE_EPILOG}" if exit_codes else shown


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


def deadline_of(timeout: float | None) -> float | None:
    """The monotonic time a command's ``--timeout`` runs out (None: never)."""
    return None if timeout is None else time.monotonic() + timeout


def remaining(deadline: float | None) -> float | None:
    return None if deadline is None else max(0.0, deadline - time.monotonic())


@contextlib.contextmanager
def command_timeout(timeout: float | None) -> Iterator[None]:
    """A wait that ran out names the command's ``--timeout``, not the rest of it that was
    left for the job it was watching last."""
    try:
        yield
    except WaitTimeout as error:
        raise WaitTimeout(error.job_id, timeout or 0.0) from None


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


def print_json(value: Any) -> None:
    sys.stdout.write(json.dumps(_dump(value), indent=2, default=str) + "\n")
    sys.stdout.flush()


def print_json_line(value: Any) -> None:
    sys.stdout.write(json.dumps(_dump(value), default=str) + "\n")
    sys.stdout.flush()


class Cli:
    """One command's run: its output mode, configuration and client."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json
        self.out = Console(highlight=False, soft_wrap=False)
        self.err = Console(stderr=True, highlight=False)
        self.config: ClientConfig | None = None
        self._client: TrifingerClient | None = None

    @property
    def client(self) -> TrifingerClient:
        assert self._client is not None
        return self._client

    def connect(self, config: ClientConfig) -> None:
        self.config = config
        self._client = TrifingerClient(config.url, config.token)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()

    def warn(self, message: str) -> None:
        self.err.print(f"[yellow]warning:[/yellow] {escape(message)}")

    def info(self, message: str, soft_wrap: bool | None = None) -> None:
        """A human note: on stderr in --json mode, so stdout stays one document.
        ``soft_wrap``: not folded at the terminal's width (a URL stays clickable)."""
        (self.err if self.as_json else self.out).print(message, soft_wrap=soft_wrap)

    def fail(self, code: int, message: str, hint: str | None = None, **extra: Any) -> NoReturn:
        if self.as_json:
            print_json({"error": {"exit_code": code, "message": message, "hint": hint, **extra}})
        self.err.print(f"[red]error:[/red] {escape(message)}")
        if hint:
            self.err.print(escape(hint))
        raise typer.Exit(code)

    def api_error(self, error: ApiError) -> NoReturn:
        """A refusal of the server as a message a person can act on."""
        detail = detail_text(error.detail)
        status = error.status_code
        if status == 401:
            source = self.config.token_source if self.config else None
            if source is None:
                message = "no API token: the server needs one"
            else:
                message = f"the server rejected the token from {source} ({detail})"
            self.fail(ExitCode.AUTH, message, LOGIN_HINT, status=status)
        if status == 403:
            self.fail(ExitCode.AUTH, f"not allowed: {detail}", LOGIN_HINT, status=status)
        if status == 429:
            running = self._active_jobs()
            hint = "your jobs now: " + running if running else None
            self.fail(ExitCode.REFUSED, f"quota exceeded: {detail}", hint, status=status)
        if status == 422:
            self.fail(ExitCode.REFUSED, f"refused: {detail}", _host_hint(detail), status=status)
        if status >= 500:
            self.fail(ExitCode.UNREACHABLE, f"server error {status}: {detail}", status=status)
        self.fail(ExitCode.REFUSED, detail, status=status)

    def _active_jobs(self) -> str:
        try:
            jobs = [
                j
                for state in (JobStatus.QUEUED, *sorted(ACTIVE_STATES))
                for j in self.client.list_jobs(state=state, limit=50).data
            ]
        except ApiError:
            return ""
        return ", ".join(f"{j.id} ({j.state})" for j in sorted(jobs, key=lambda j: j.id))


def _host_hint(detail: str) -> str | None:
    allowed = re.search(r"allowed hosts: (.+)$", detail)
    if not allowed:
        return None
    return (
        f"the cluster fetches only from {allowed.group(1)}; push the repository "
        "there and submit that URL (--repo https://...)"
    )


def detail_text(detail: Any) -> str:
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
            cli.connect(resolve(url, token))
        yield cli
    except ConfigError as error:
        cli.fail(ExitCode.USAGE, str(error))
    except ServerUnreachable as error:
        source = cli.config.url_source if cli.config else "--url"
        cli.fail(
            ExitCode.UNREACHABLE,
            f"cannot reach the server at {error.url} ({error.cause})",
            f"the URL came from {source}; check it, or that the server is up",
            url=error.url,
        )
    except ApiError as error:
        cli.api_error(error)
    except WaitTimeout as error:
        cli.fail(
            ExitCode.STOPPED, f"{error}; it keeps running (trifinger-submit watch {error.job_id})"
        )
    except ChecksumMismatch as error:
        cli.fail(ExitCode.FAILED, str(error))
    except (CheckoutError, ExperimentConfigError) as error:
        cli.fail(ExitCode.USAGE, str(error))
    finally:
        cli.close()


def follow(
    cli: Cli,
    fetch: Callable[[], Followed],
    running: Callable[[Followed], bool],
    progress: Callable[[Followed], str],
    show: Callable[[Followed], None],
    timeout: float | None,
    what: str,
) -> Followed:
    """``status --wait``: fetch until ``running`` is false, printing each new
    ``progress`` line; past ``timeout`` show the last state and exit STOPPED."""
    deadline = deadline_of(timeout)
    item = fetch()
    last = ""
    while running(item):
        left = remaining(deadline)
        if left is not None and left <= 0:
            show(item)
            cli.fail(ExitCode.STOPPED, f"{what} has not ended after {timeout:g} s")
        line = progress(item)
        if line != last:
            cli.info(line)
            last = line
        time.sleep(FOLLOW_POLL_S if left is None else min(FOLLOW_POLL_S, left))
        item = fetch()
    return item
