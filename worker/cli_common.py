"""What every ``trifinger-worker`` command shares: the error console and the exit codes
(``trifinger_cluster.client.exit_codes``, the table of every command line)."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.markup import escape

from trifinger_cluster.client.exit_codes import STATE_EXIT, ExitCode

console = Console(stderr=True)

#: the exit code of a job's end: the one table of every command line (docs/cli.md)
EXIT_CODES = STATE_EXIT
EXIT_USAGE = ExitCode.USAGE


def usage_error(message: str) -> typer.Exit:
    console.print(f"[red]error:[/red] {escape(message)}")
    return typer.Exit(EXIT_USAGE)
