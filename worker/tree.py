"""Walking and removing directory trees that user content made: without recursion.

A repository can nest directories thousands deep. Python 3.11's ``os.walk`` and
``shutil.rmtree`` recurse once per level and raise ``RecursionError`` past about 1000,
which would turn the user's odd repository into a worker crash (``host_error``) and
leave the folder behind. Here the walk keeps its own stack and refuses trees deeper than
a bound, and removal is left to ``rm -rf``, which handles any depth.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

#: No policy repository needs more; deeper trees are refused as the user's mistake.
MAX_TREE_DEPTH = 64


class TreeTooDeep(Exception):
    def __init__(self, path: str, max_depth: int) -> None:
        super().__init__(f"{path} lies more than {max_depth} directories deep")
        self.path = path
        self.max_depth = max_depth


def walk(
    root: Path | str, max_depth: int = MAX_TREE_DEPTH, skip: frozenset[str] = frozenset()
) -> Iterator[tuple[str, list[str], list[str]]]:
    """Like ``os.walk(root)`` top-down, without following symlinks, iteratively.

    Yields ``(dirpath, dirnames, filenames)``; symlinks to directories are listed among
    ``dirnames`` but not entered; names in ``skip`` are neither listed nor entered.
    """
    stack: list[tuple[str, int]] = [(os.fspath(root), 0)]
    while stack:
        dirpath, depth = stack.pop()
        if depth > max_depth:
            raise TreeTooDeep(os.path.relpath(dirpath, root), max_depth)
        dirnames: list[str] = []
        filenames: list[str] = []
        try:
            entries = list(os.scandir(dirpath))
        except (FileNotFoundError, NotADirectoryError):
            continue
        for entry in entries:
            if entry.name in skip:
                continue
            try:
                is_dir = entry.is_dir(follow_symlinks=False) or (
                    entry.is_symlink() and entry.is_dir()
                )
            except OSError:
                is_dir = False
            (dirnames if is_dir else filenames).append(entry.name)
        yield dirpath, dirnames, filenames
        for name in reversed(dirnames):
            path = os.path.join(dirpath, name)
            if not os.path.islink(path):
                stack.append((path, depth + 1))


def remove_tree(path: Path | str) -> None:
    """Remove ``path`` and everything below it, however deep; missing is fine."""
    if not os.path.lexists(path):
        return
    subprocess.run(
        ["rm", "-rf", "--one-file-system", "--", os.fspath(path)],
        check=False,
        stdin=subprocess.DEVNULL,
        capture_output=True,
    )
