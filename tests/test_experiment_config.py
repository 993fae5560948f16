"""``trifinger.toml``: parsing, validation, and messages that say what to fix."""

from __future__ import annotations

import pytest

from trifinger_cluster.policy_interface.experiment_config import (
    CONFIG_FILE_NAME,
    ExperimentConfigError,
    load_experiment_config,
    parse_experiment_config,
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
