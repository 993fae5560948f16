"""Parsing and validation of a policy repository's ``trifinger.toml``.

Format (the same as the public TriFinger RL cluster)::

    [trifinger_rl_experiment]
    task = "push"                              # optional: the default task
    push_policy = "my_package.policies.PushPolicy"
    lift_policy = "my_package.policies.LiftPolicy"

The file is the user's: whatever it holds (another encoding, binary data, deep nesting,
megabytes, a directory or a link in its place, values of the wrong type) ends in an
:class:`ExperimentConfigError` whose message says what to fix, never in another exception
(which a worker would take for a fault of its own).
"""

from __future__ import annotations

import codecs
import errno
import os
import re
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .tasks import TASKS, Task, TaskName, UnknownTaskError, get_task

CONFIG_FILE_NAME = "trifinger.toml"
SECTION = "trifinger_rl_experiment"
#: A trifinger.toml needs a few lines; a larger file is not read.
MAX_CONFIG_BYTES = 64 * 1024
#: Longer class paths are refused (a module path is also a file path, and ends up in
#: every message about the policy).
MAX_CLASS_PATH_CHARS = 200
_CLASS_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+$")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_EXAMPLE = 'push_policy = "my_package.module.PolicyClass"'
#: Characters of a value from the file quoted in a message at most.
_SHOWN_CHARS = 60
#: Unknown keys named in a message at most.
_SHOWN_KEYS = 5
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


class ExperimentConfigError(ValueError):
    """trifinger.toml is missing or wrong; the message says how to fix it."""


@dataclass(frozen=True)
class ExperimentConfig:
    default_task: TaskName | None
    policies: dict[TaskName, str]

    def policy_for(self, task: Task) -> str:
        """The class path of the policy for ``task``, or an error naming the key to add."""
        try:
            return self.policies[task.name]
        except KeyError:
            raise ExperimentConfigError(
                f"{CONFIG_FILE_NAME} has no policy for task {task.name.value!r}; add "
                f'{task.toml_policy_key} = "pkg.module.Class" to the [{SECTION}] section'
            ) from None

    def resolve_task(self, requested: str | None) -> Task:
        """The requested task, else the file's ``task``; it must have a policy."""
        if requested is None and self.default_task is None:
            raise ExperimentConfigError(
                f"no task given and {CONFIG_FILE_NAME} sets none; pass --task push|lift or "
                f'add task = "push" to the [{SECTION}] section'
            )
        name = requested if requested is not None else self.default_task
        assert name is not None
        task = get_task(name)
        self.policy_for(task)
        return task


def _shown(value: object) -> str:
    """``repr(value)``, cut to a length that fits in a message."""
    text = repr(value)
    return text if len(text) <= _SHOWN_CHARS else text[:_SHOWN_CHARS] + "..."


def _key_shown(key: str) -> str:
    return key if _BARE_KEY.match(key) and len(key) <= _SHOWN_CHARS else _shown(key)


def _type_name(value: object) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a number", list: "an array"}
    return "a table" if isinstance(value, dict) else names.get(type(value), "a date or time")


def _load_toml(text: str, source: str) -> dict[str, object]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ExperimentConfigError(f"{source} is not valid TOML: {error}") from None
    except RecursionError:
        raise ExperimentConfigError(
            f"{source} nests arrays or inline tables too deeply to be read; trifinger.toml "
            f"needs only a [{SECTION}] section with {_EXAMPLE}"
        ) from None
    except ValueError as error:
        # what tomllib lets through, e.g. an integer of more than 4300 digits
        raise ExperimentConfigError(f"{source} is not valid TOML: {error}") from None


def parse_experiment_config(text: str, source: str = CONFIG_FILE_NAME) -> ExperimentConfig:
    data = _load_toml(text, source)
    section = data.get(SECTION)
    if isinstance(section, list):
        raise ExperimentConfigError(
            f"{source} has no [{SECTION}] section, only an array of tables "
            f"[[{SECTION}]]; write the section once, as [{SECTION}] with {_EXAMPLE}"
        )
    if section is not None and not isinstance(section, dict):
        raise ExperimentConfigError(
            f"{source} has no [{SECTION}] section ({SECTION} = {_shown(section)} is a value, "
            f"not a table); write [{SECTION}] on a line of its own, followed by {_EXAMPLE}"
        )
    if section is None:
        raise ExperimentConfigError(f"{source} has no [{SECTION}] section; add one with {_EXAMPLE}")
    known_keys = {"task"} | {t.toml_policy_key for t in TASKS.values()}
    unknown = sorted(set(section) - known_keys)
    if unknown:
        named = ", ".join(_key_shown(k) for k in unknown[:_SHOWN_KEYS])
        if len(unknown) > _SHOWN_KEYS:
            named += f" and {len(unknown) - _SHOWN_KEYS} more"
        raise ExperimentConfigError(
            f"{source}: unknown key(s) {named} in [{SECTION}]; "
            f"allowed: {', '.join(sorted(known_keys))}"
        )
    default_task: TaskName | None = None
    if "task" in section:
        value = section["task"]
        known = ", ".join(t.value for t in TaskName)
        if not isinstance(value, str):
            raise ExperimentConfigError(
                f"{source}: task = {_shown(value)} is {_type_name(value)}, not a string; "
                f'write task = "push" or task = "lift"'
            )
        try:
            default_task = get_task(value).name
        except UnknownTaskError:
            raise ExperimentConfigError(
                f"{source}: unknown task {_shown(value)}; use one of: {known}"
            ) from None
    policies: dict[TaskName, str] = {}
    for task in TASKS.values():
        value = section.get(task.toml_policy_key)
        if value is None:
            continue
        if isinstance(value, str) and len(value) > MAX_CLASS_PATH_CHARS:
            raise ExperimentConfigError(
                f"{source}: {task.toml_policy_key} is {len(value)} characters long, over the "
                f'limit of {MAX_CLASS_PATH_CHARS}; write it as "pkg.module.Class"'
            )
        if not isinstance(value, str) or not _CLASS_PATH.match(value):
            raise ExperimentConfigError(
                f"{source}: {task.toml_policy_key} = {_shown(value)} is not a class path; "
                f'write it as "pkg.module.Class"'
            )
        policies[task.name] = value
    if not policies:
        raise ExperimentConfigError(
            f"{source}: [{SECTION}] names no policy; add {_EXAMPLE} "
            f'or lift_policy = "my_package.module.PolicyClass"'
        )
    if default_task is not None and default_task not in policies:
        key = TASKS[default_task].toml_policy_key
        raise ExperimentConfigError(
            f"{source}: task = {default_task.value!r} but {key} is not set; add "
            f'{key} = "pkg.module.Class"'
        )
    return ExperimentConfig(default_task=default_task, policies=policies)


def decode_experiment_config(data: bytes, source: str = CONFIG_FILE_NAME) -> str:
    """The text of a trifinger.toml read as bytes; it must be UTF-8 (TOML requires it)."""
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise ExperimentConfigError(
            f"{source} is not UTF-8 text: it starts with the bytes {data[:2].hex(' ')} (a "
            "UTF-16 byte-order mark); save it as UTF-8"
        )
    if data.startswith(codecs.BOM_UTF8):
        raise ExperimentConfigError(
            f"{source} starts with a UTF-8 byte-order mark, which TOML does not allow; save "
            "it as UTF-8 without BOM"
        )
    if b"\0" in data:
        line = data[: data.index(b"\0")].count(b"\n") + 1
        raise ExperimentConfigError(
            f"{source} contains a NUL byte (line {line}), so it is not a text file; "
            f"trifinger.toml must be UTF-8 text with a [{SECTION}] section"
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data[: error.start].count(b"\n") + 1
        raise ExperimentConfigError(
            f"{source} is not UTF-8 text: byte 0x{data[error.start]:02x} on line {line} is "
            "not valid UTF-8; save it as UTF-8"
        ) from None


def parse_experiment_config_bytes(data: bytes, source: str = CONFIG_FILE_NAME) -> ExperimentConfig:
    """:func:`parse_experiment_config` of a file's raw bytes (size, encoding checked)."""
    if len(data) > MAX_CONFIG_BYTES:
        raise _too_large(source, len(data))
    return parse_experiment_config(decode_experiment_config(data, source), source)


def _too_large(source: str, size: int | None) -> ExperimentConfigError:
    size_text = "more than" if size is None else f"{size} bytes,"
    return ExperimentConfigError(
        f"{source} is {size_text} over the limit of {MAX_CONFIG_BYTES} bytes; trifinger.toml "
        f"needs only a [{SECTION}] section with {_EXAMPLE}"
    )


def _read_config_file(path: Path) -> bytes:
    """At most ``MAX_CONFIG_BYTES`` of a regular file, never following a symlink and never
    blocking (a FIFO in its place is refused, not opened for a read that waits)."""
    source = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | _NOFOLLOW | _NONBLOCK)
    except FileNotFoundError:
        raise ExperimentConfigError(
            f"{source} not found; create it with a [{SECTION}] section containing {_EXAMPLE}"
        ) from None
    except OSError as error:
        if error.errno == errno.ELOOP and path.is_symlink():
            raise ExperimentConfigError(
                f"{source} is a symbolic link; commit trifinger.toml itself as a regular "
                "file, not a link"
            ) from None
        if error.errno in (errno.EACCES, errno.EPERM):
            raise ExperimentConfigError(
                f"{source} cannot be read (permission denied); make it readable"
            ) from None
        raise
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise ExperimentConfigError(
                f"{source} is a directory; trifinger.toml must be a file with a [{SECTION}] "
                f"section containing {_EXAMPLE}"
            )
        if not stat.S_ISREG(mode):
            raise ExperimentConfigError(
                f"{source} is not a regular file; make trifinger.toml a text file with a "
                f"[{SECTION}] section containing {_EXAMPLE}"
            )
        chunks: list[bytes] = []
        size = 0
        while size <= MAX_CONFIG_BYTES:
            chunk = os.read(fd, MAX_CONFIG_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > MAX_CONFIG_BYTES:
            st_size = os.fstat(fd).st_size
            raise _too_large(source, st_size if st_size > MAX_CONFIG_BYTES else None)
        return b"".join(chunks)
    finally:
        os.close(fd)


def load_experiment_config(repository: Path) -> ExperimentConfig:
    """``repository``'s trifinger.toml; any problem of the file is an
    :class:`ExperimentConfigError` saying what to fix."""
    path = Path(repository) / CONFIG_FILE_NAME
    return parse_experiment_config_bytes(_read_config_file(path), source=str(path))
