"""What every ``trifinger-worker`` command shares: the error console and the exit codes."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.markup import escape

from trifinger_cluster.policy_interface.protocol.names import JobStatus

console = Console(stderr=True)

#: Exit codes: 0 succeeded, 1 the policy failed, 2 usage error, 4 cancelled, 5 host error.
EXIT_CODES = {
    JobStatus.SUCCEEDED: 0,
    JobStatus.FAILED: 1,
    JobStatus.CANCELLED: 4,
    JobStatus.TIMED_OUT: 4,
    JobStatus.HOST_ERROR: 5,
}
EXIT_USAGE = 2


def usage_error(message: str) -> typer.Exit:
    console.print(f"[red]error:[/red] {escape(message)}")
    return typer.Exit(EXIT_USAGE)
