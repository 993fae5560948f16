"""The robot's token, from a file only its owner may read.

The token is never on a command line (``/proc/PID/cmdline`` is readable by every local
user): it comes from ``TRIFINGER_WORKER_ROBOT_TOKEN`` or from the file that
``TRIFINGER_WORKER_ROBOT_TOKEN_FILE`` (``--robot-token-file``) names.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

#: a token file larger than this is not a token file
_MAX_TOKEN_FILE_BYTES = 4096


class ConfigurationError(RuntimeError):
    """The worker's configuration cannot work: the message says what to change."""


def read_token_file(path: Path) -> str:
    """The robot token in ``path``: a regular file that only its owner may read or write
    (``chmod 600``); surrounding whitespace is dropped."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError as error:
        raise ConfigurationError(
            f"cannot read the robot token file {path}: {error.strerror}"
        ) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ConfigurationError(f"the robot token file {path} is not a regular file")
        if mode & 0o077:
            raise ConfigurationError(
                f"the robot token file {path} is accessible to group or others (mode "
                f"{stat.S_IMODE(mode):04o}); make it readable by its owner only: chmod 600 {path}"
            )
        data = os.read(fd, _MAX_TOKEN_FILE_BYTES + 1)
    finally:
        os.close(fd)
    try:
        token = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        token = ""
    if not token or len(data) > _MAX_TOKEN_FILE_BYTES or any(c.isspace() for c in token):
        raise ConfigurationError(
            f"the robot token file {path} does not hold one token; write only the token that "
            "'trifinger-cluster robots add NAME' printed into it"
        )
    return token
