"""``trifinger-submit videos JOB``: an ended job's episode videos, rendered now by the
robot that ran it (for a job that has none: more than 8 episodes, ``--no-video``, or
they were unavailable)."""

from __future__ import annotations

from typing import Annotated

import typer

from .cli_common import JsonOption, TokenOption, UrlOption, print_json, session
from .cli_format import video_text
from .exit_codes import ExitCode

EXAMPLES = """\b
Examples:
  trifinger-submit videos 42          # ask the robot to render them
  trifinger-submit videos 42 --wait   # and wait until they are there
  trifinger-submit download 42 --only episode-000.mp4"""


def videos(
    job: Annotated[int, typer.Argument(help="The job id.")],
    wait: Annotated[
        bool, typer.Option("--wait", help="Wait until the videos are there (or not).")
    ] = False,
    timeout: Annotated[
        float | None,
        typer.Option("--timeout", min=1, help="With --wait: give up after this many seconds."),
    ] = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Render an ended job's episode videos now, on the robot that ran it."""
    if timeout is not None and not wait:
        raise typer.BadParameter("--timeout bounds --wait: pass both, or neither")
    with session(url, token, as_json) as cli:
        found = cli.client.request_videos(job)
        if wait:
            found = cli.client.wait_videos(job, timeout=timeout)
        if as_json:
            print_json(found)
            return
        cli.out.print(f"job {found.id}: videos {video_text(found)}", soft_wrap=True)
        if wait and not found.video_state.is_settled:  # --timeout ran out
            cli.err.print("gave up waiting; `trifinger-submit status JOB` shows where they are")
            raise typer.Exit(ExitCode.STOPPED)
