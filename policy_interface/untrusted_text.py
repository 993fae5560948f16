"""Text that a policy or a repository wrote, made safe once, where it enters.

A policy's exception message, a line git printed about the user's tree, a file name: each
can reach JSON (httpx encodes UTF-8), HDF5 (UTF-8 strings), a terminal (``trifinger-submit
logs``), an HTML page and an operator's chat webhook. :func:`safe_text` makes it safe for
all of them at once, and readable: what it changes is shown as a Python escape, so the
user still sees what their code produced.

- a lone surrogate (``chr(0xD800)``; also what a non-UTF-8 file name decodes to) cannot be
  encoded as UTF-8 at all: shown as ``\\ud800``;
- control characters other than newline and tab (NUL, ESC of the terminal's colour,
  title, clipboard and clear-screen sequences, CR that overwrites a line, C1 controls such
  as the one-byte CSI, DEL): shown as ``\\x1b`` and the like;
- the bidirectional overrides and isolates, which make a terminal or page show text in
  another order than it is read ("Trojan source"): shown as ``\\u202e`` and the like.

Markup of a particular sink (HTML, Slack's ``<!channel>``) is that sink's to escape.
"""

from __future__ import annotations

import re

#: Every character :func:`safe_text` escapes. Newline and tab are kept: they keep a
#: traceback or a build log readable.
_UNSAFE = re.compile(
    "[\x00-\x08\x0b-\x1f\x7f-\x9f"  # C0 but tab and newline, DEL, C1
    "\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069"  # bidirectional marks and overrides
    "\ud800-\udfff]"  # lone surrogates (a str holds them; UTF-8 cannot)
)
#: What a cut-off text ends with.
CUT_MARK = "…"


def _escaped(match: re.Match[str]) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code <= 0xFF else f"\\u{code:04x}"


def safe_text(text: str, limit: int | None = None) -> str:
    """``text`` with every unsafe character shown as its escape (see the module), cut to
    ``limit`` characters (ending in :data:`CUT_MARK`) if given."""
    safe = _UNSAFE.sub(_escaped, text)
    if limit is not None and len(safe) > limit:
        safe = safe[: max(limit - len(CUT_MARK), 0)] + CUT_MARK
    return safe


def is_safe_text(text: str) -> bool:
    """True if :func:`safe_text` would leave ``text`` (uncut) as it is."""
    return _UNSAFE.search(text) is None
