"""``trifinger-submit``: submit policies to the TriFinger cluster, watch them, get results.

    trifinger-submit login --url https://cluster.example.org
    trifinger-submit submit --wait            # from the policy's git checkout
    trifinger-submit results 42
    trifinger-submit open 42                  # the job's page on the dashboard
    trifinger-submit download 42 --only episodes.hdf5
    trifinger-submit campaign create crr --task push --dataset real-expert --algorithm CRR \\
        --seed-repo https://github.com/me/crr@3f2a9c1 --seed-repo ...
    trifinger-submit leaderboard push --format latex
    trifinger-submit collect create push-expert --repo https://github.com/me/expert@3f2a9c1 \\
        --task push --episodes 3840
    trifinger-submit dataset build push-expert --out data/

Every command takes ``--json`` (one JSON document on stdout; ``watch`` and ``logs -f``
write one JSON object per line) and ``--url``/``--token`` (else ``TRIFINGER_URL`` /
``TRIFINGER_TOKEN``, else the file ``login`` writes; see ``config.py``). The exit codes
are :class:`~.exit_codes.ExitCode` (docs/cli.md).

This module only assembles the commands, each in a module of its own. None of them
imports the worker or the server: a plain install (no extras) runs every command, and
``validate`` calls the worker's command line only when it is installed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import typer

from . import (
    cli_campaign,
    cli_collect,
    cli_download,
    cli_jobs,
    cli_leaderboard,
    cli_login,
    cli_open,
    cli_submit,
    cli_validate,
    cli_videos,
)
from .cli_common import command_line_app, examples
from .exit_codes import EXIT_CODE_EPILOG

PROGRAM = "trifinger-submit"

app: typer.Typer = command_line_app(
    PROGRAM,
    "Submit policies to the TriFinger robot cluster, watch them live, get results.",
    pretty_exceptions_enable=False,
)


def _example(*lines: str) -> str:
    return examples(PROGRAM, *lines, exit_codes=False)


def _register(command: Callable[..., Any], shown: str, name: str | None = None) -> None:
    app.command(name, epilog=f"{shown}\n\n{EXIT_CODE_EPILOG}")(command)


_register(cli_login.login, cli_login.EXAMPLES)
_register(cli_submit.submit, cli_submit.EXAMPLES)
_register(
    cli_jobs.status, _example("status                 # robots and your active jobs", "status 42")
)
_register(
    cli_jobs.list_command,
    _example("list", "list --state failed --limit 5", "list --all --json"),
    name="list",
)
_register(cli_jobs.watch, _example("watch 42", "watch 42 --timeout 600 --json"))
_register(cli_jobs.logs, _example("logs 42", "logs -f 42"))
_register(cli_jobs.results, _example("results 42", "results e7      # an evaluation"))
_register(cli_download.download, cli_download.EXAMPLES)
_register(cli_open.open_page, cli_open.EXAMPLES, name="open")
_register(cli_videos.videos, cli_videos.EXAMPLES)
_register(cli_jobs.cancel, _example("cancel 42"))
_register(cli_validate.validate, cli_validate.EXAMPLES)
_register(cli_leaderboard.leaderboard, cli_leaderboard.EXAMPLES)
app.add_typer(cli_campaign.app, name="campaign", epilog=EXIT_CODE_EPILOG)
app.add_typer(cli_collect.app, name="collect", epilog=EXIT_CODE_EPILOG)
app.add_typer(cli_collect.dataset_app, name="dataset", epilog=EXIT_CODE_EPILOG)


if __name__ == "__main__":  # pragma: no cover
    app()
