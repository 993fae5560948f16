"""``trifinger-submit login``: check a server URL and a token, then store them (0600)."""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from .cli_common import Cli, JsonOption, UrlOption, print_json, session
from .config import URL_ENV, ClientConfig, load_config, save_config
from .exit_codes import ExitCode
from .terminal_text import escape

EXAMPLES = """\b
Examples:
  trifinger-submit login --url https://cluster.example.org   # asks for the token
  pass show trifinger | trifinger-submit login --url https://cluster.example.org --with-token"""


def login(
    url: UrlOption = None,
    with_token: Annotated[
        bool,
        typer.Option(
            "--with-token", help="Read the token from standard input (for scripts and pipes)."
        ),
    ] = False,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            hidden=True,
            help="Deprecated: the token lands in the shell's history; use --with-token.",
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Store the server URL and your token (0600) after checking them with the server.

    The token is asked for without echo, or read from standard input with --with-token."""
    with session(url, None, as_json, connect=False) as cli:
        found_url = url or os.environ.get(URL_ENV) or load_config().url
        if not found_url:
            found_url = typer.prompt("Server URL", err=True)
        secret = _token(cli, with_token, token)
        base = found_url.rstrip("/")
        cli.connect(ClientConfig(base, secret, "--url", "the token given to login"))
        cli.client.list_jobs(limit=1)  # 401 for a bad token, unreachable for a bad URL
        path = save_config(base, secret)
        if as_json:
            print_json({"url": base, "config": str(path)})
        else:
            cli.out.print(f"Logged in to {escape(base)}; saved to {escape(str(path))} (mode 0600)")


def _token(cli: Cli, with_token: bool, token: str | None) -> str:
    """The token: from stdin (--with-token), the deprecated --token, else a hidden prompt."""
    if with_token and token:
        cli.fail(
            ExitCode.USAGE, "give the token either on standard input (--with-token) or --token"
        )
    if with_token:
        read = sys.stdin.read().strip()
        if not read:
            cli.fail(ExitCode.USAGE, "--with-token: standard input held no token")
        return read
    if token:
        cli.warn(
            "--token puts the token in your shell's history; pipe it in with --with-token "
            "(or let login ask for it)"
        )
        return token
    secret: str = typer.prompt("API token (from your cluster admin)", hide_input=True, err=True)
    return secret.strip()
