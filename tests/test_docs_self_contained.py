"""The repository explains itself: no tracked file points outside it, every relative link
of the README and docs/ resolves to a file of the repository (and an anchor to a heading),
every file path the docs name in backticks exists, and docs/architecture.md's state
machines and timing diagram are the code's."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import job_states, robot_states
from trifinger_cluster.server.models import RobotState

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ARCHITECTURE = ROOT / "docs" / "architecture.md"

#: the names of a design document that lives outside the repository
OUTSIDE = re.compile(r"\.\./shared|shared/DESIGN|DESIGN\.md")


def tracked_files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True
    ).stdout.decode()
    return [ROOT / name for name in filter(None, listed.split("\0"))]


def test_no_tracked_file_points_outside_the_repository() -> None:
    this_file = Path(__file__).resolve()
    offenders = []
    for path in tracked_files():
        if path == this_file or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # binary
        offenders += [
            f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
            for number, line in enumerate(text.splitlines(), 1)
            if OUTSIDE.search(line)
        ]
    assert not offenders, "\n".join(offenders)


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to dashes."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", markdown.read_text(encoding="utf-8"), flags=re.DOTALL)
    return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, re.MULTILINE)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc: Path) -> None:
    broken = []
    for target in LINK.findall(doc.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        resolved = (doc.parent / path_part).resolve() if path_part else doc
        if not resolved.is_relative_to(ROOT) or not resolved.exists():
            broken.append(target)
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{doc.name}: {broken}"


#: a path of the repository in backticks: `worker/job.py`, `docs/design.md`, `server/api/`
REPO_PATH = re.compile(
    r"`((?:policy_interface|client|worker|server|docs|tests|bench|scripts|docker|deploy"
    r"|examples)/[\w./-]*)`"
)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_named_files_exist(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    missing = [name for name in REPO_PATH.findall(text) if not (ROOT / name).exists()]
    assert not missing, f"{doc.name} names files that do not exist: {missing}"


def table_rows(section: str) -> dict[str, set[str]]:
    """The ``| from | to |`` table under the heading ``section`` of architecture.md."""
    text = ARCHITECTURE.read_text(encoding="utf-8")
    start = text.index(f"\n### {section}\n")
    end = text.find("\n#", start + 1)
    rows: dict[str, set[str]] = {}
    for line in text[start:end].splitlines():
        if not line.startswith("| `"):  # the header, the rule, and the diagram above
            continue
        state, targets = (cell.strip() for cell in line.strip("| ").split("|"))
        rows[state.strip("`")] = (
            set() if targets == "— (final)" else {t.strip(" `") for t in targets.split(",")}
        )
    return rows


def test_the_job_state_table_is_the_server_s() -> None:
    expected = {
        state.value: {target.value for target in targets}
        for state, targets in job_states.ALLOWED_TRANSITIONS.items()
    }
    assert table_rows("Job states") == expected
    assert set(expected) == {state.value for state in JobStatus}


def test_the_robot_state_table_is_the_server_s() -> None:
    expected = {
        state.value: {target.value for target in targets}
        for state, targets in robot_states.ALLOWED_TRANSITIONS.items()
    }
    assert table_rows("Robot states") == expected
    assert set(expected) == {state.value for state in RobotState}


def docstring(relative: str) -> str:
    module = ast.parse((ROOT / relative).read_text(encoding="utf-8"))
    return ast.get_docstring(module) or ""


def code_blocks(text: str) -> list[str]:
    return re.findall(r"```\n(.*?)```", text, flags=re.DOTALL)


@pytest.mark.parametrize(
    "source", ["worker/control_loop.py", "server/job_states.py", "server/robot_states.py"]
)
def test_the_diagrams_are_the_docstrings(source: str) -> None:
    """Each diagram of a module's docstring is in architecture.md, line for line."""
    doc_lines = {
        line.rstrip()
        for block in code_blocks(ARCHITECTURE.read_text())
        for line in block.splitlines()
    }
    diagrams = re.findall(r"::\n\n((?:    .*\n|\n)+)", docstring(source) + "\n")
    assert diagrams, f"{source} has no diagram"
    for diagram in diagrams:
        for line in diagram.splitlines():
            if line.strip():
                assert line.removeprefix("    ").rstrip() in doc_lines, f"{source}: {line!r}"
