"""What every run of the suite reports about itself: where the time went, and what did not run.

- ``test-times.json`` (in the rootdir, or ``$TRIFINGER_TEST_TIMES``): the run's wall time,
  the seconds of every module (setup, call and teardown of its tests, summed) and the
  slowest tests. The suite's budget is kept by reading it, not by guessing.
- At the end of the terminal report: the number of skipped tests, grouped by reason.
- With ``CI=true``, a test that would skip because a part of the host is missing (the
  reason starts with :data:`MISSING_ON_HOST`) fails instead: CI must run every test, and a
  machine without bubblewrap or cgroups must not pass by running fewer of them.

conftest.py imports the hooks below, so they run in every pytest process (with
pytest-xdist, the controller gets the workers' reports and writes the file).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import pytest

#: The prefix of a skip reason that means "this host lacks a part the test needs".
MISSING_ON_HOST = "missing on this host: "
#: How many of the slowest tests the file lists.
SLOWEST = 50
#: The environment variable that names the file (default: test-times.json in the rootdir).
TIMES_FILE_ENV = "TRIFINGER_TEST_TIMES"

_durations: dict[str, float] = defaultdict(float)
_skips: Counter[str] = Counter()
_started = time.monotonic()


def missing_on_host(what: str) -> str:
    """A skip reason for a missing host part; under ``CI=true`` the test fails with it."""
    return MISSING_ON_HOST + what


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in {"1", "true", "yes"}


def _skip_reason(report: pytest.TestReport | pytest.CollectReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        reason = str(longrepr[2])
        return reason.removeprefix("Skipped: ")
    return str(longrepr)


def _fail_if_missing_in_ci(report: pytest.TestReport | pytest.CollectReport) -> None:
    if report.skipped and in_ci() and MISSING_ON_HOST in _skip_reason(report):
        report.outcome = "failed"
        report.longrepr = (
            f"CI=true, and a part these tests need is {_skip_reason(report)} "
            "(`bash scripts/install-system-deps.sh` installs the Debian packages; "
            "the per-job limits need root and cgroup v2)"
        )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[Any]) -> Any:
    outcome = yield
    _fail_if_missing_in_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Any:
    # a module that skips itself at import (allow_module_level=True)
    outcome = yield
    _fail_if_missing_in_ci(outcome.get_result())


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _durations[report.nodeid] += report.duration
    if report.skipped and report.when in {"setup", "call"}:
        _skips[_skip_reason(report)] += 1


def pytest_collectreport(report: pytest.CollectReport) -> None:
    # a module that skips itself at import (allow_module_level=True) skips at collection
    if report.skipped:
        _skips[_skip_reason(report)] += 1  # type: ignore[arg-type]


def _times_file(config: pytest.Config) -> Path:
    return Path(os.environ.get(TIMES_FILE_ENV) or config.rootpath / "test-times.json")


def _module_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def pytest_sessionfinish(session: pytest.Session) -> None:
    if hasattr(session.config, "workerinput") or not _durations:
        return  # an xdist worker: the controller has its reports
    modules: dict[str, float] = defaultdict(float)
    for nodeid, seconds in _durations.items():
        modules[_module_of(nodeid)] += seconds
    slowest = sorted(_durations.items(), key=lambda item: -item[1])[:SLOWEST]
    summary = {
        "wall_s": round(time.monotonic() - _started, 1),
        "tests": len(_durations),
        "test_seconds": round(sum(_durations.values()), 1),
        "modules": {
            name: round(seconds, 1)
            for name, seconds in sorted(modules.items(), key=lambda item: -item[1])
        },
        "slowest": [{"test": nodeid, "s": round(seconds, 2)} for nodeid, seconds in slowest],
        "skipped": dict(_skips.most_common()),
    }
    _times_file(session.config).write_text(json.dumps(summary, indent=1) + "\n")


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    if hasattr(config, "workerinput"):
        return
    write = terminalreporter.write_line
    total = sum(_skips.values())
    terminalreporter.section("skipped tests", sep="-")
    write(f"{total} skipped" + (":" if total else ""))
    for reason, count in _skips.most_common():
        write(f"  {count:4d}  {reason}")
    if _durations:
        write(f"times of every module and the {SLOWEST} slowest tests: {_times_file(config)}")
