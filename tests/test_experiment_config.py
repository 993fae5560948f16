"""``trifinger.toml``: parsing, validation, and messages that say what to fix."""

from __future__ import annotations

import contextlib
import os
import random
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from trifinger_cluster.policy_interface.experiment_config import (
    CONFIG_FILE_NAME,
    ExperimentConfigError,
    load_experiment_config,
    parse_experiment_config,
    parse_experiment_config_bytes,
)
from trifinger_cluster.policy_interface.tasks import LIFT, PUSH, TaskName

SECTION = "[trifinger_rl_experiment]"


def test_full_config():
    config = parse_experiment_config(
        f"{SECTION}\n"
        'task = "lift"\n'
        'push_policy = "my_pkg.policies.PushPolicy"\n'
        'lift_policy = "my_pkg.sub.mod.LiftPolicy"\n'
    )
    assert config.default_task is TaskName.LIFT
    assert config.policy_for(PUSH) == "my_pkg.policies.PushPolicy"
    assert config.policy_for(LIFT) == "my_pkg.sub.mod.LiftPolicy"
    assert config.resolve_task(None) is LIFT
    assert config.resolve_task("push") is PUSH


def test_task_is_optional_with_an_explicit_one():
    config = parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\n')
    assert config.default_task is None
    assert config.resolve_task("push") is PUSH
    with pytest.raises(ExperimentConfigError, match=r"pass --task push\|lift"):
        config.resolve_task(None)


def test_missing_file_says_what_to_create(tmp_path):
    with pytest.raises(ExperimentConfigError) as error:
        load_experiment_config(tmp_path)
    message = str(error.value)
    assert str(tmp_path / CONFIG_FILE_NAME) in message
    assert "not found" in message
    assert SECTION in message and "push_policy" in message


def test_load_reads_the_file_and_names_it_in_errors(tmp_path):
    (tmp_path / CONFIG_FILE_NAME).write_text(f'{SECTION}\npush_policy = "pkg.mod.Cls"\n')
    assert load_experiment_config(tmp_path).policy_for(PUSH) == "pkg.mod.Cls"
    (tmp_path / CONFIG_FILE_NAME).write_text(f'{SECTION}\npush_policy = "nodots"\n')
    with pytest.raises(ExperimentConfigError, match=str(tmp_path / CONFIG_FILE_NAME)):
        load_experiment_config(tmp_path)


def test_no_section():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config('[tool.other]\npush_policy = "a.B"\n')
    message = str(error.value)
    assert f"has no {SECTION} section" in message
    assert 'push_policy = "my_package.module.PolicyClass"' in message


def test_section_that_is_not_a_table():
    with pytest.raises(ExperimentConfigError, match=r"has no .* section"):
        parse_experiment_config('trifinger_rl_experiment = "push"\n')


def test_invalid_toml():
    with pytest.raises(ExperimentConfigError, match="is not valid TOML") as error:
        parse_experiment_config(f'{SECTION}\npush_policy = "unterminated\n', source="repo/x.toml")
    assert "repo/x.toml" in str(error.value)
    assert "line 2" in str(error.value)


@pytest.mark.parametrize(
    "value",
    ['"NoModule"', '"pkg..Cls"', '"pkg.mod.Cls "', '"1pkg.Cls"', '"pkg-name.Cls"', "42", '""'],
)
def test_bad_class_path(value):
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f"{SECTION}\npush_policy = {value}\n")
    message = str(error.value)
    assert "push_policy" in message and "is not a class path" in message
    assert '"pkg.module.Class"' in message


def test_unknown_key_lists_the_allowed_ones():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\npush_polcy = "a.C"\n')
    message = str(error.value)
    assert "unknown key(s) push_polcy" in message
    assert "allowed: lift_policy, push_policy, task" in message


def test_task_without_its_policy():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\ntask = "lift"\npush_policy = "a.B"\n')
    message = str(error.value)
    assert "task = 'lift' but lift_policy is not set" in message
    assert 'lift_policy = "pkg.module.Class"' in message


def test_no_policy_at_all():
    with pytest.raises(ExperimentConfigError, match="names no policy; add push_policy"):
        parse_experiment_config(f'{SECTION}\ntask = "push"\n')
    with pytest.raises(ExperimentConfigError, match="names no policy"):
        parse_experiment_config(f"{SECTION}\n")


def test_unknown_task_in_the_file():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\ntask = "stack"\npush_policy = "a.B"\n')
    message = str(error.value)
    assert "unknown task 'stack'" in message and "push, lift" in message


def test_requested_task_without_a_policy_names_the_key_to_add():
    config = parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\n')
    with pytest.raises(ExperimentConfigError) as error:
        config.resolve_task("lift")
    message = str(error.value)
    assert "no policy for task 'lift'" in message
    assert 'lift_policy = "pkg.module.Class"' in message and SECTION in message


def test_requested_unknown_task():
    config = parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\n')
    with pytest.raises(ValueError, match="unknown task 'stack'; use one of: push, lift"):
        config.resolve_task("stack")


# -- whatever the user's file holds: an ExperimentConfigError saying what to fix -------------

VALID = f'{SECTION}\npush_policy = "pkg.mod.Cls"\n'


def _load_bytes(tmp_path, data: bytes) -> str:
    (tmp_path / CONFIG_FILE_NAME).write_bytes(data)
    with pytest.raises(ExperimentConfigError) as error:
        load_experiment_config(tmp_path)
    message = str(error.value)
    assert str(tmp_path / CONFIG_FILE_NAME) in message
    return message


def test_utf16_byte_order_mark_from_the_issue(tmp_path):
    message = _load_bytes(tmp_path, b"\xff\xfe[trifinger_rl_experiment]\n")
    assert "is not UTF-8 text" in message and "ff fe" in message
    assert "UTF-16 byte-order mark" in message and "save it as UTF-8" in message


def test_utf16_encoded_file(tmp_path):
    message = _load_bytes(tmp_path, VALID.encode("utf-16"))
    assert "UTF-16" in message and "save it as UTF-8" in message


def test_latin1_file_names_the_byte_and_line(tmp_path):
    message = _load_bytes(tmp_path, f"{SECTION}\n# caf\xe9\n".encode("latin-1") + b"x = 1\n")
    assert "is not UTF-8 text: byte 0xe9 on line 2" in message
    assert "save it as UTF-8" in message


def test_utf8_byte_order_mark(tmp_path):
    message = _load_bytes(tmp_path, b"\xef\xbb\xbf" + VALID.encode())
    assert "byte-order mark" in message and "without BOM" in message


def test_binary_file(tmp_path):
    message = _load_bytes(tmp_path, bytes(range(256)) * 4)
    assert "NUL byte (line 1)" in message and "not a text file" in message
    assert "UTF-8 text with a [trifinger_rl_experiment] section" in message


def test_deep_nesting_from_the_issue(tmp_path):
    message = _load_bytes(tmp_path, b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n")
    assert "nests arrays or inline tables too deeply" in message
    assert 'push_policy = "my_package.module.PolicyClass"' in message


def test_deep_inline_tables(tmp_path):
    message = _load_bytes(tmp_path, b"a = " + b"{b = " * 3000 + b"1" + b"}" * 3000 + b"\n")
    assert "too deeply" in message


def test_an_integer_of_5000_digits(tmp_path):
    message = _load_bytes(tmp_path, f"{SECTION}\ntask = 1{'0' * 5000}\n".encode())
    assert "is not valid TOML" in message and "digits" in message


@pytest.mark.parametrize("size", [64 * 1024 + 1, 20 * 1024 * 1024])
def test_huge_file(tmp_path, size):
    data = VALID.encode() + b"#" * (size - len(VALID) - 1) + b"\n"
    message = _load_bytes(tmp_path, data)
    assert f"is {size} bytes, over the limit of 65536 bytes" in message
    assert "[trifinger_rl_experiment]" in message


def test_the_largest_allowed_file_is_read(tmp_path):
    data = VALID.encode() + b"#" * (64 * 1024 - len(VALID) - 1) + b"\n"
    assert len(data) == 64 * 1024
    (tmp_path / CONFIG_FILE_NAME).write_bytes(data)
    assert load_experiment_config(tmp_path).policy_for(PUSH) == "pkg.mod.Cls"


def test_a_directory_in_its_place(tmp_path):
    (tmp_path / CONFIG_FILE_NAME).mkdir()
    (tmp_path / CONFIG_FILE_NAME / "x.toml").write_text(VALID)
    with pytest.raises(
        ExperimentConfigError, match=r"is a directory; trifinger\.toml must be a file"
    ):
        load_experiment_config(tmp_path)


def test_a_symlink_in_its_place_is_refused(tmp_path):
    (tmp_path / "real.toml").write_text(VALID)
    (tmp_path / CONFIG_FILE_NAME).symlink_to("real.toml")
    with pytest.raises(ExperimentConfigError) as error:
        load_experiment_config(tmp_path)
    assert "is a symbolic link; commit trifinger.toml itself as a regular file" in str(error.value)


def test_a_dangling_symlink(tmp_path):
    (tmp_path / CONFIG_FILE_NAME).symlink_to("/nonexistent/trifinger.toml")
    with pytest.raises(ExperimentConfigError, match="is a symbolic link"):
        load_experiment_config(tmp_path)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / CONFIG_FILE_NAME)  # nobody writes: a blocking open would hang
    with pytest.raises(ExperimentConfigError, match="is not a regular file"):
        load_experiment_config(tmp_path)


#: who reads the unreadable file when the tests run as root (CI does), which reads any file
UNPRIVILEGED_UID = 65534  # nobody

_LOAD_AS_UNPRIVILEGED = """
import sys
from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError, load_experiment_config,
)
try:
    load_experiment_config(sys.argv[1])
except ExperimentConfigError as error:
    print(error)
"""


def test_an_unreadable_file():
    # a folder of its own that an unprivileged user may enter (tmp_path's parent is 0700)
    with tempfile.TemporaryDirectory(prefix="trifinger-unreadable-") as folder:
        os.chmod(folder, 0o755)
        path = Path(folder) / CONFIG_FILE_NAME
        path.write_text(VALID)
        path.chmod(0)
        if os.geteuid() != 0:
            with pytest.raises(ExperimentConfigError) as error:
                load_experiment_config(folder)
            message = str(error.value)
        else:
            as_nobody = [
                "setpriv", f"--reuid={UNPRIVILEGED_UID}", f"--regid={UNPRIVILEGED_UID}",
                "--clear-groups", "--",
            ]  # fmt: skip
            result = subprocess.run(
                [*as_nobody, sys.executable, "-c", _LOAD_AS_UNPRIVILEGED, folder],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert result.returncode == 0, result.stderr
            message = result.stdout
    assert re.search(r"cannot be read \(permission denied\)", message), message


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ("task = 5\npush_policy = 'a.B'", "task = 5 is an integer, not a string"),
        ("task = ['push']\npush_policy = 'a.B'", "task = ['push'] is an array, not a string"),
        ("task = true\npush_policy = 'a.B'", "task = True is a boolean, not a string"),
        ("task = 1979-05-27\npush_policy = 'a.B'", "is a date or time, not a string"),
        ("task = {name = 'push'}\npush_policy = 'a.B'", "is a table, not a string"),
        ("push_policy = ['a.B']", "push_policy = ['a.B'] is not a class path"),
        ("push_policy = {module = 'a', class = 'B'}", "is not a class path"),
        ("push_policy = 1.5", "push_policy = 1.5 is not a class path"),
    ],
)
def test_values_of_the_wrong_type(body, expected):
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f"{SECTION}\n{body}\n")
    message = str(error.value)
    assert expected in message, message
    assert 'task = "push"' in message or '"pkg.module.Class"' in message


def test_section_as_an_array_of_tables():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config('[[trifinger_rl_experiment]]\npush_policy = "a.B"\n')
    message = str(error.value)
    assert "only an array of tables [[trifinger_rl_experiment]]" in message
    assert "as [trifinger_rl_experiment]" in message


def test_long_values_are_cut_in_messages():
    long_value = "x" * 10_000
    for body in (
        f'task = "{long_value}"\npush_policy = "a.B"',
        f'push_policy = "{long_value}"',
        f"push_policy = [{', '.join(['1'] * 5000)}]",
    ):
        with pytest.raises(ExperimentConfigError) as error:
            parse_experiment_config(f"{SECTION}\n{body}\n")
        assert len(str(error.value)) < 400, str(error.value)


def test_a_class_path_that_is_too_long():
    path = ".".join(["pkg"] * 100) + ".Cls"
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\npush_policy = "{path}"\n')
    assert "push_policy is 403 characters long, over the limit of 200" in str(error.value)


def test_many_unknown_keys_are_summarised():
    keys = "\n".join(f"key{i} = 1" for i in range(1000))
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\n{keys}\n')
    message = str(error.value)
    assert "and 995 more" in message and "allowed: lift_policy, push_policy, task" in message
    assert len(message) < 300


def test_unknown_keys_with_odd_characters_are_quoted():
    with pytest.raises(ExperimentConfigError) as error:
        parse_experiment_config(f'{SECTION}\npush_policy = "a.B"\n"line\\nbreak" = 1\n')
    assert "unknown key(s) 'line\\nbreak'" in str(error.value)


def test_the_bytes_of_a_file_are_checked_as_on_disk():
    assert parse_experiment_config_bytes(VALID.encode()).policy_for(PUSH) == "pkg.mod.Cls"
    with pytest.raises(ExperimentConfigError, match="is not UTF-8 text"):
        parse_experiment_config_bytes(b"\xff\xfe", source="x.toml")
    with pytest.raises(ExperimentConfigError, match="over the limit"):
        parse_experiment_config_bytes(b"#" * (64 * 1024 + 1))


def test_random_damage_only_ever_raises_the_config_error(tmp_path):
    """Mutations of a valid file: each one loads or raises ExperimentConfigError."""
    rng = random.Random(20240611)
    base = (
        f'{SECTION}\ntask = "push"\npush_policy = "pkg.mod.Cls"\n'
        'lift_policy = "pkg.mod.Lift"\n[other]\nx = [1, {a = "b"}, 1979-05-27T07:32:00Z]\n'
    ).encode()
    alphabet = b"[]{}=\"'\n\\.,#x\x00\xff\xc3\x80 \t1-:"
    path = tmp_path / CONFIG_FILE_NAME
    for _ in range(1500):
        data = bytearray(base)
        for _ in range(rng.randint(1, 6)):
            position = rng.randrange(len(data) + 1)
            action = rng.random()
            if action < 0.4:
                data.insert(position, rng.choice(alphabet))
            elif action < 0.7 and position < len(data):
                del data[position]
            elif position < len(data):
                data[position] = rng.randrange(256)
        path.write_bytes(bytes(data))
        with contextlib.suppress(ExperimentConfigError):
            load_experiment_config(tmp_path)
