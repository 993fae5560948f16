"""The exit codes of every trifinger-cluster command line, stated once.

``trifinger-submit``, ``trifinger-cluster`` and ``trifinger-worker`` exit with these;
``docs/cli.md`` and each command's ``--help`` show the table (:data:`EXIT_CODE_EPILOG`).
2 stays the usage error because Click (under Typer) exits 2 for a bad option itself.
"""

from __future__ import annotations

import enum

from trifinger_cluster.policy_interface.protocol.names import JobStatus


class ExitCode(enum.IntEnum):
    #: the command did what it was asked; a job it waited for succeeded
    OK = 0
    #: the job (or a self-test, a validation, a download's checksum) failed
    FAILED = 1
    #: a bad command line, a missing setting or file: nothing was asked of the server
    USAGE = 2
    #: no answer from the server (connection, DNS, timeout) or a 5xx server error
    UNREACHABLE = 3
    #: the job was cancelled or timed out, or ``--timeout``/``--wait`` ran out first
    STOPPED = 4
    #: the robot's side failed the job, not the policy (retried on another robot)
    HOST_ERROR = 5
    #: no token, or the server refused it or its role (401, 403)
    AUTH = 6
    #: the server refused the request: not found, invalid, conflict, quota (4xx)
    REFUSED = 7


#: the exit code a job's final (or attempt-over) state means
STATE_EXIT: dict[str, ExitCode] = {
    JobStatus.SUCCEEDED: ExitCode.OK,
    JobStatus.FAILED: ExitCode.FAILED,
    JobStatus.CANCELLED: ExitCode.STOPPED,
    JobStatus.TIMED_OUT: ExitCode.STOPPED,
    JobStatus.HOST_ERROR: ExitCode.HOST_ERROR,
}


def exit_for_state(state: str) -> ExitCode:
    """The exit code for a job that ended in ``state`` (OK for a state that is not final)."""
    return STATE_EXIT.get(state, ExitCode.OK)


#: the table for ``--help`` (``\b`` keeps Click from re-wrapping the lines)
EXIT_CODE_EPILOG = "\b\nExit codes:\n" + "\n".join(
    f"  {code.value}  {text}"
    for code, text in (
        (ExitCode.OK, "success"),
        (ExitCode.FAILED, "the job or action failed"),
        (ExitCode.USAGE, "usage error (bad option, missing setting)"),
        (ExitCode.UNREACHABLE, "server unreachable, or a server error (5xx)"),
        (ExitCode.STOPPED, "cancelled, timed out, or --timeout passed first"),
        (ExitCode.HOST_ERROR, "host error (the robot's side failed the job)"),
        (ExitCode.AUTH, "no token, or the token was refused (401/403)"),
        (ExitCode.REFUSED, "the server refused the request (not found, invalid, quota)"),
    )
)
