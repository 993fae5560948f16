"""Text from the server, for the terminal.

A job's error, its log lines and a repository's name come from a policy or a repository
in the end. The worker and the server make them safe already; the client does it once
more where it prints, so that an old job's text, or a server of another version, can
never move the cursor, set the window title or write the clipboard of whoever looks.
"""

from __future__ import annotations

from rich.markup import escape as escape_markup

from trifinger_cluster.policy_interface.untrusted_text import safe_text


def escape(text: str) -> str:
    """``text`` for a rich console: control characters shown as escapes, markup escaped."""
    shown: str = escape_markup(safe_text(text))
    return shown
