#!/usr/bin/env bash
# Installs what the tests need into .venv and runs every check: lint, types, tests.
#
#   scripts/test.sh [PYTEST ARGS]   every check; PYTEST ARGS narrow the tests (e.g. a file)
#   scripts/test.sh --stress        the long sweeps instead (marker "stress": the 200
#                                   self-test placements); before a release, and after
#                                   touching the self-test or the resets
#
# The tests run in two phases, and both always run:
#   1. the tests that measure real time (marker "serial"), alone on the machine;
#   2. all others on every CPU (pytest-xdist), a test module per worker process, so that
#      a module's shared cluster or build is set up once; a worker process per CPU, each
#      kept to its CPU (tests/conftest.py). (Three on two CPUs were no faster and made
#      live-cluster tests fail for want of CPU.) The modules go out in the order
#      tests/conftest.py gives them, slowest first (--no-loadscope-reorder: pytest-xdist
#      would otherwise send the modules with most tests first).
# Each phase writes where its time went (test-times-serial.json, test-times.json) and
# lists its skipped tests. With CI=true a test whose host part is missing fails.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install.sh "test,torch"   # on top of "all"

if [ "${1:-}" = "--stress" ]; then
    shift
    exec .venv/bin/pytest -q -n auto --dist loadfile --no-loadscope-reorder -m stress "$@"
fi

.venv/bin/ruff check .
.venv/bin/mypy
# the import rules between the packages (pyproject.toml [tool.importlinter])
.venv/bin/lint-imports --no-cache --no-logo

# pytest exits 5 when the arguments select no test of a phase: that phase has nothing to do
run_phase() {
    local status=0
    "$@" || status=$?
    if [ "$status" -eq 5 ]; then status=0; fi
    return "$status"
}
failed=0
TRIFINGER_TEST_TIMES=test-times-serial.json \
    run_phase .venv/bin/pytest -q -m "serial and not stress" "$@" || failed=1
# the slowest tests are listed at the end, so that the suite's time has no surprises
TRIFINGER_TEST_TIMES=test-times.json \
    run_phase .venv/bin/pytest -q -n auto --dist loadfile --no-loadscope-reorder --durations=25 \
    -m "not serial and not stress" "$@" || failed=1
exit "$failed"
