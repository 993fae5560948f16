"""The test suite's time per module, before against after, from the files the suite writes.

Every pytest run writes ``test-times.json`` (``tests/suite_report.py``); ``scripts/test.sh``
writes one per phase (``test-times-serial.json``, ``test-times.json``). This prints a
Markdown table of the seconds of each module (setup, call and teardown of its tests) in
the runs given for "before" and for "after", the modules that changed most first, and each
side's wall time. Phases of one run are added up.

    python bench/suite_times.py --before OLD.json --after test-times-serial.json test-times.json
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any


def load(paths: list[Path]) -> tuple[dict[str, float], float, int]:
    """Seconds per module, wall seconds and tests of the runs in ``paths`` together."""
    modules: dict[str, float] = defaultdict(float)
    wall = 0.0
    tests = 0
    for path in paths:
        run: dict[str, Any] = json.loads(path.read_text())
        for name, seconds in run["modules"].items():
            modules[name] += seconds
        wall += run["wall_s"]
        tests += run["tests"]
    return modules, wall, tests


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", nargs="+", type=Path, required=True)
    parser.add_argument("--after", nargs="+", type=Path, required=True)
    parser.add_argument("--top", type=int, default=40, help="rows (the rest are summed)")
    args = parser.parse_args()
    before, before_wall, before_tests = load(args.before)
    after, after_wall, after_tests = load(args.after)
    names = sorted(set(before) | set(after), key=lambda n: -max(before.get(n, 0), after.get(n, 0)))
    print("| module | before s | after s |")
    print("|---|---:|---:|")
    for name in names[: args.top]:
        print(f"| `{name}` | {before.get(name, 0):.0f} | {after.get(name, 0):.0f} |")
    rest = names[args.top :]
    if rest:
        print(
            f"| {len(rest)} other modules | {sum(before.get(n, 0) for n in rest):.0f} | "
            f"{sum(after.get(n, 0) for n in rest):.0f} |"
        )
    print(
        f"| **test seconds (all modules)** | **{sum(before.values()):.0f}** | "
        f"**{sum(after.values()):.0f}** |"
    )
    print(f"| **pytest wall time** | **{before_wall:.0f}** | **{after_wall:.0f}** |")
    print(f"| tests | {before_tests} | {after_tests} |")


if __name__ == "__main__":
    main()
