"""``trifinger-submit open JOB``: the job's page on the dashboard (its timeline, episodes,
latency, videos and files), in a web browser; its URL where no browser can be opened."""

from __future__ import annotations

import os
import sys
import webbrowser
from typing import Annotated

import typer

from .cli_common import JsonOption, TokenOption, UrlOption, print_json, session
from .terminal_text import escape

EXAMPLES = """\b
Examples:
  trifinger-submit open 42            # in the browser ($BROWSER, else the system's)
  trifinger-submit open 42 --print    # only print the page's URL"""

#: systems whose browsers need a graphical display (X11 or Wayland) to show a window
_DISPLAY_SYSTEMS = ("linux", "freebsd", "openbsd", "netbsd")


def why_no_browser() -> str | None:
    """Why no browser window can be opened here, or None when one may be: ``$BROWSER``
    names a browser (``webbrowser`` runs it), or there is a display. Without a display,
    ``webbrowser`` would start a text browser in this terminal, if it found one."""
    if os.environ.get("BROWSER"):
        return None
    if sys.platform.startswith(_DISPLAY_SYSTEMS) and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset; BROWSER names none)"
    return None


def open_page(
    job: Annotated[int, typer.Argument(help="The job id.")],
    print_only: Annotated[
        bool, typer.Option("--print", help="Only print the page's URL; open nothing.")
    ] = False,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Open the job's page in a web browser (where none can be, print its URL)."""
    with session(url, token, as_json) as cli:
        # a job that is not there (or not yours) is refused here, not by a page in a browser
        found = cli.client.get_job(job)
        page = cli.client.job_page_url(found.id)
        if print_only:
            reason: str | None = "--print"
            opened = False
        else:
            reason = why_no_browser()
            opened = reason is None and webbrowser.open(page)
            if reason is None and not opened:
                reason = "no browser could be started"
        if as_json:
            print_json({"job": found.id, "url": page, "opened": opened, "reason": reason})
        elif opened:
            cli.out.print(f"opened the page of job {found.id}: {escape(page)}", soft_wrap=True)
        else:
            cli.out.print(escape(page), soft_wrap=True)
            if not print_only:
                cli.err.print(
                    f"could not open a browser ({reason}): the page of job {found.id} is "
                    "at the URL above",
                    soft_wrap=True,
                )
