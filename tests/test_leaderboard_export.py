"""The leaderboard's exports (``server/leaderboard_export.py``: CSV, Markdown, LaTeX) and
figures (``server/leaderboard_plots.py``: PNG), from boards built straight from the
API models."""

from __future__ import annotations

import csv
import io
import re
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor

import pytest
from matplotlib import image

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    Comparison,
    LeaderboardCell,
    LeaderboardMetric,
    LeaderboardPublic,
    LeaderboardRow,
    TaskTablePublic,
    TaskTableRow,
)
from trifinger_cluster.policy_interface.protocol.names import TaskName
from trifinger_cluster.server.leaderboard_export import (
    ExportFormat,
    escape_latex,
    escape_markdown,
    export,
    latex_cell,
    leaderboard_csv,
    leaderboard_latex,
    leaderboard_markdown,
    markdown_cell,
    task_table_csv,
    task_table_latex,
    task_table_markdown,
)
from trifinger_cluster.server.leaderboard_plots import (
    DPI,
    FIGURE_SIZE_IN,
    momentary_success_png,
    normalised_png,
    success_per_robot_png,
)
from trifinger_cluster.server.leaderboard_stats import score_group


def cell(
    values: list[float],
    mean: float | None,
    std: float | None,
    *,
    bold: bool = False,
    stars: int = 0,
    p_value: float | None = None,
) -> LeaderboardCell:
    return LeaderboardCell(
        values=values, mean=mean, std=std, bold=bold, stars=stars, p_value=p_value
    )


BEST = cell([0.8, 0.9, 0.82], 0.84, 0.06, bold=True, stars=2, p_value=0.004)
PLAIN = cell([0.5, 0.45, 0.55], 0.5, 0.05)
SINGLE = cell([0.25], 0.25, None)
EMPTY = cell([], None, None)


def row(
    algorithm: str,
    row_cell: LeaderboardCell,
    *,
    normalised: float | None = None,
    per_robot: dict[str, LeaderboardCell] | None = None,
    momentary_success: list[float] | None = None,
) -> LeaderboardRow:
    return LeaderboardRow(
        algorithm=algorithm,
        campaign=f"{algorithm}-campaign",
        cell=row_cell,
        normalised=normalised,
        n_seeds=3,
        n_counted=len(row_cell.values) * 6,
        n_failed=1,
        n_missing=2,
        per_robot=per_robot or {},
        momentary_success=momentary_success or [],
    )


def board(
    rows: list[LeaderboardRow],
    *,
    comparison: Comparison = Comparison.ALL_OTHERS,
    metric: LeaderboardMetric = LeaderboardMetric.SUCCESS,
    ddof: int = 1,
    robots: list[str] | None = None,
    data: float | None = 0.76,
) -> LeaderboardPublic:
    return LeaderboardPublic(
        task=TaskName.PUSH,
        dataset="real-expert",
        robot_set="standard",
        metric=metric,
        comparison=comparison,
        ddof=ddof,
        data=data,
        data_source="operator: alice",
        rows=rows,
        robots=robots or [],
        curve_bin_s=0.2,
    )


BOARD = board(
    [
        row("CRR", BEST, normalised=1.105),
        row("BC", PLAIN, normalised=0.658),
        row("IQL_v2", SINGLE),
        row("untried", EMPTY),
    ]
)


def task_table(
    comparison: Comparison = Comparison.SECOND_BEST,
    metric: LeaderboardMetric = LeaderboardMetric.SUCCESS,
) -> TaskTablePublic:
    return TaskTablePublic(
        task=TaskName.LIFT,
        robot_set="standard",
        metric=metric,
        comparison=comparison,
        ddof=1,
        algorithms=["CRR", "BC"],
        rows=[
            TaskTableRow(
                dataset="real-expert",
                data=0.76,
                data_source="operator: alice",
                cells={"CRR": BEST, "BC": PLAIN},
            ),
            TaskTableRow(
                dataset="real-weak&mixed",
                data=None,
                data_source=None,
                cells={"CRR": cell([0.3, 0.35], 0.325, 0.035, stars=1, p_value=0.03), "BC": None},
            ),
        ],
        normalised={"CRR": 1.105, "BC": None},
        normalised_over={"CRR": 1, "BC": 0},
    )


def csv_rows(text: str) -> tuple[str, list[dict[str, str]]]:
    """The leading comment line and the rows, as a reader of the file would get them."""
    first_line, _, rest = text.partition("\n")
    assert first_line.startswith("# ")
    return first_line, list(csv.DictReader(io.StringIO(rest)))


def markdown_table_lines(text: str) -> list[list[str]]:
    lines = [line for line in text.splitlines() if line.startswith("|")]
    # an escaped pipe is no column break
    return [
        [part.strip() for part in line.replace("\\|", "\0").strip("|").split("|")] for line in lines
    ]


# -- cells ----------------------------------------------------------------------------


def test_markdown_cells() -> None:
    assert markdown_cell(BEST, 2) == "**0.84 ± 0.06** \\*\\*"
    assert markdown_cell(cell([0.8, 0.9], 0.84, 0.06, bold=True, stars=1), 2) == (
        "**0.84 ± 0.06** \\*"
    )
    assert markdown_cell(cell([0.8, 0.9], 0.84, 0.06, bold=True), 2) == "**0.84 ± 0.06**"
    assert markdown_cell(PLAIN, 2) == "0.50 ± 0.05"
    assert markdown_cell(SINGLE, 2) == "0.25"
    assert markdown_cell(EMPTY, 2) == "–"
    assert markdown_cell(None, 2) == "–"


def test_latex_cells_in_the_papers_style() -> None:
    assert latex_cell(cell([0.8, 0.9], 0.84, 0.06, stars=1), 2) == r"\( 0.84 \pm 0.06 \)$^{*}$"
    assert latex_cell(BEST, 2) == r"\( \mathbf{0.84 \pm 0.06} \)$^{**}$"
    assert latex_cell(cell([0.8, 0.9], 0.84, 0.06, bold=True), 2) == (
        r"\( \mathbf{0.84 \pm 0.06} \)"
    )
    assert latex_cell(PLAIN, 2) == r"\( 0.50 \pm 0.05 \)"
    assert latex_cell(SINGLE, 2) == r"\( 0.25 \)"
    assert latex_cell(EMPTY, 2) == "--"
    assert latex_cell(None, 2) == "--"


def test_returns_have_no_decimals_and_no_negative_zero() -> None:
    returns = cell([1000.0, 1164.8], 1082.4, 61.6, bold=True, stars=1)
    assert latex_cell(returns, 0) == r"\( \mathbf{1082 \pm 62} \)$^{*}$"
    assert markdown_cell(cell([-0.4, -0.2], -0.3, 0.14), 0) == "0 ± 0"
    table = board([row("CRR", returns)], metric=LeaderboardMetric.RETURN, data=1000.2)
    assert r"\( \mathbf{1082 \pm 62} \)$^{*}$" in leaderboard_latex(table)
    assert "| data | 1000 |" in leaderboard_markdown(table)


def test_escape_latex() -> None:
    assert escape_latex("CRR_v2 & BC 50% #1 $5 {x} a~b c^d e\\f") == (
        r"CRR\_v2 \& BC 50\% \#1 \$5 \{x\} a\textasciitilde{}b c\textasciicircum{}d "
        r"e\textbackslash{}f"
    )
    assert escape_latex("two\n\nlines") == "two lines"


def test_escape_markdown() -> None:
    assert escape_markdown("a_b*c|d`e[f]<g>") == r"a\_b\*c\|d\`e\[f\]\<g\>"


# -- a leaderboard --------------------------------------------------------------------


def test_leaderboard_csv_parses_back() -> None:
    comment, rows = csv_rows(leaderboard_csv(BOARD))
    assert "ddof=1" in comment
    assert "Welch's t-test against all other algorithms" in comment
    assert [r["algorithm"] for r in rows] == ["CRR", "BC", "IQL_v2", "untried"]
    crr, bc, iql, untried = rows
    assert float(crr["mean"]) == 0.84 and float(crr["std"]) == 0.06
    assert (crr["n_seeds"], crr["bold"], crr["stars"]) == ("3", "true", "2")
    assert float(crr["p_value"]) == 0.004
    assert [float(v) for v in crr["values"].split(";")] == [0.8, 0.9, 0.82]
    assert float(crr["normalised"]) == 1.105
    assert float(crr["data"]) == 0.76 and crr["data_source"] == "operator: alice"
    assert (crr["campaign"], crr["campaign_seeds"]) == ("CRR-campaign", "3")
    assert (crr["n_counted"], crr["n_failed"], crr["n_missing"]) == ("18", "1", "2")
    assert (bc["bold"], bc["stars"], bc["p_value"]) == ("false", "0", "")
    assert (iql["n_seeds"], iql["std"]) == ("1", "")
    assert (untried["mean"], untried["std"], untried["n_seeds"], untried["values"]) == (
        "",
        "",
        "0",
        "",
    )
    assert untried["normalised"] == ""


def test_leaderboard_csv_keeps_full_precision() -> None:
    precise = cell([1 / 3, 2 / 3], 0.5, 0.23570226039551587)
    _, rows = csv_rows(leaderboard_csv(board([row("x", precise)])))
    assert float(rows[0]["std"]) == 0.23570226039551587
    assert [float(v) for v in rows[0]["values"].split(";")] == [1 / 3, 2 / 3]


def test_leaderboard_markdown_shape() -> None:
    text = leaderboard_markdown(BOARD)
    table = markdown_table_lines(text)
    header, alignment, data, *rows = table
    assert header == [
        "Algorithm",
        "Success rate",
        "Normalised",
        "Seeds",
        "Trials counted",
        "Failed",
        "Missing",
    ]
    assert all(len(line) == len(header) for line in table)
    assert alignment[0] == ":---" and set(alignment[1:]) == {":---:"}
    assert data[:2] == ["data", "0.76"]
    assert rows[0] == ["CRR", "**0.84 ± 0.06** \\*\\*", "1.10", "3", "18", "1", "2"]
    assert rows[1][:3] == ["BC", "0.50 ± 0.05", "0.66"]
    assert rows[2][:3] == ["IQL\\_v2", "0.25", "–"]
    assert rows[3][:2] == ["untried", "–"]
    note = text.rstrip("\n").splitlines()[-1]
    assert note.startswith("mean ± std over seeds (ddof=1); \\* p < 0.05, \\*\\* p < 0.01")
    assert "Welch's t-test against all other algorithms" in note
    assert "operator: alice" in note


def test_markdown_renders_bold_with_literal_stars() -> None:
    """Rendered by a CommonMark parser with GitHub's tables: the bold cell is bold, its
    stars and the names' underscores and pipes stay literal."""
    markdown_it = pytest.importorskip("markdown_it")
    weird = row("a_b_|c*", cell([0.1, 0.2], 0.15, 0.07))
    html = (
        markdown_it.MarkdownIt("commonmark")
        .enable("table")
        .render(leaderboard_markdown(board([row("CRR", BEST), weird])))
    )
    # the cells' alignment is no concern here
    html = re.sub(r' style="[^"]*"', "", html)
    assert "<td><strong>0.84 ± 0.06</strong> **</td>" in html
    assert "<td>a_b_|c*</td>" in html
    assert "<th>Algorithm</th>" in html
    # the note: its stars are not emphasis
    assert "* p &lt; 0.05, ** p &lt; 0.01" in html


def test_leaderboard_latex_is_a_booktabs_tabular() -> None:
    text = leaderboard_latex(BOARD)
    lines = text.splitlines()
    assert lines[0].startswith("% caption: mean \\( \\pm \\) std over seeds (ddof=1); ")
    assert "Welch's \\( t \\)-test against all other algorithms" in lines[0]
    assert lines[1] == r"\begin{tabular}{lcccccc}"
    assert lines[2] == r"\toprule"
    assert lines[3] == (
        r"Algorithm & Success rate & Normalised & Seeds & Trials counted & Failed & Missing \\"
    )
    assert lines[4] == r"\midrule"
    assert lines[5] == r"data & \( 0.76 \) &  &  &  &  &  \\"
    assert lines[6] == r"CRR & \( \mathbf{0.84 \pm 0.06} \)$^{**}$ & \( 1.10 \) & 3 & 18 & 1 & 2 \\"
    assert lines[7] == r"BC & \( 0.50 \pm 0.05 \) & \( 0.66 \) & 3 & 18 & 1 & 2 \\"
    assert lines[8].startswith(r"IQL\_v2 & \( 0.25 \) & -- &")
    assert lines[9].startswith(r"untried & -- & -- &")
    assert lines[10:] == [r"\bottomrule", r"\end{tabular}"]
    for body_line in [lines[3], *lines[5:10]]:
        assert body_line.count("&") == 6


def test_latex_escapes_the_names() -> None:
    text = leaderboard_latex(board([row("A&B_1%#$", BEST)]))
    assert r"A\&B\_1\%\#\$ & \( \mathbf{0.84 \pm 0.06} \)$^{**}$" in text


# -- a task's table -------------------------------------------------------------------


def test_task_table_csv_one_row_per_dataset() -> None:
    comment, rows = csv_rows(task_table_csv(task_table()))
    assert "ddof=1" in comment and "Welch's t-test against the second best" in comment
    assert [r["dataset"] for r in rows] == ["real-expert", "real-weak&mixed"]
    expert, weak = rows
    cell_columns = ("mean", "std", "n_seeds", "bold", "stars", "p_value")
    assert list(expert) == [
        "dataset",
        "data",
        "data_source",
        *(f"{algorithm}:{column}" for algorithm in ("CRR", "BC") for column in cell_columns),
    ]
    assert float(expert["data"]) == 0.76 and expert["data_source"] == "operator: alice"
    assert float(expert["CRR:mean"]) == 0.84 and expert["CRR:bold"] == "true"
    assert (expert["CRR:stars"], float(expert["CRR:p_value"])) == ("2", 0.004)
    assert (expert["BC:n_seeds"], expert["BC:bold"], expert["BC:p_value"]) == ("3", "false", "")
    assert (weak["data"], weak["data_source"]) == ("", "")
    assert float(weak["CRR:std"]) == 0.035 and weak["CRR:stars"] == "1"
    # no campaign of BC on this dataset: every field empty
    assert [weak[f"BC:{c}"] for c in ("mean", "std", "n_seeds", "bold", "stars")] == [""] * 5


def test_task_table_markdown_in_the_papers_layout() -> None:
    text = task_table_markdown(task_table())
    header, _, expert, weak, normalised = markdown_table_lines(text)
    assert header == ["Dataset", "data", "CRR", "BC"]
    assert expert == ["real-expert", "0.76", "**0.84 ± 0.06** \\*\\*", "0.50 ± 0.05"]
    assert weak == ["real-weak&mixed", "–", "0.33 ± 0.04 \\*", "–"]
    # CRR's normalised value averages 1 of the 2 datasets
    assert normalised == ["normalised", "", "1.10 (1/2)", "–"]
    assert "Welch's t-test against the second best" in text


def test_task_table_latex_in_the_papers_layout() -> None:
    lines = task_table_latex(task_table()).splitlines()
    assert lines[0].startswith("% caption: ") and "(ddof=1)" in lines[0]
    assert lines[1:5] == [
        r"\begin{tabular}{lccc}",
        r"\toprule",
        r"Dataset & data & CRR & BC \\",
        r"\midrule",
    ]
    assert lines[5] == (
        r"real-expert & \( 0.76 \) & \( \mathbf{0.84 \pm 0.06} \)$^{**}$ & \( 0.50 \pm 0.05 \) \\"
    )
    assert lines[6] == r"real-weak\&mixed & -- & \( 0.33 \pm 0.04 \)$^{*}$ & -- \\"
    assert lines[7:] == [
        r"\midrule",
        r"normalised &  & 1.10 (1/2) & -- \\",
        r"\bottomrule",
        r"\end{tabular}",
    ]


def test_every_export_states_ddof_and_test() -> None:
    population = board([row("CRR", BEST)], ddof=0, comparison=Comparison.SECOND_BEST)
    for fmt in ExportFormat:
        text = export(population, fmt)
        assert "ddof=0" in text and "Welch's" in text and "the second best" in text
        text = export(task_table(comparison=Comparison.ALL_OTHERS), fmt)
        assert "ddof=1" in text and "all other algorithms" in text


def test_export_dispatches_on_the_board_and_format() -> None:
    assert [fmt.value for fmt in ExportFormat] == ["csv", "markdown", "latex"]
    assert export(BOARD, ExportFormat("csv")) == leaderboard_csv(BOARD)
    assert export(BOARD, ExportFormat.MARKDOWN) == leaderboard_markdown(BOARD)
    assert export(BOARD, ExportFormat.LATEX) == leaderboard_latex(BOARD)
    table = task_table()
    assert export(table, ExportFormat.CSV) == task_table_csv(table)
    assert export(table, ExportFormat.MARKDOWN) == task_table_markdown(table)
    assert export(table, ExportFormat.LATEX) == task_table_latex(table)


def test_scored_cells_reach_the_export() -> None:
    """The statistics' cells as they are: the best bold and starred in the export."""
    values = {"CRR": [0.8, 0.9, 0.85, 0.95, 0.9], "BC": [0.7, 0.75, 0.8, 0.7, 0.65]}
    cells = score_group(values, Comparison.ALL_OTHERS)
    scored = board([row(name, cells[name]) for name in values])
    text = leaderboard_latex(scored)
    # CRR: mean 4.4 / 5 = 0.88, std sqrt(0.013 / 4) = 0.057; p = 0.002 (two stars)
    assert r"CRR & \( \mathbf{0.88 \pm 0.06} \)$^{**}$" in text
    assert r"BC & \( 0.72 \pm 0.06 \) &" in text


# -- plots ----------------------------------------------------------------------------

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EXPECTED_SHAPE = (round(FIGURE_SIZE_IN[1] * DPI), round(FIGURE_SIZE_IN[0] * DPI))


def decoded(png: bytes) -> tuple[int, ...]:
    assert png.startswith(PNG_SIGNATURE)
    pixels = image.imread(io.BytesIO(png), format="png")
    return tuple(pixels.shape[:2])


def robot_board(scale: float) -> LeaderboardPublic:
    return board(
        [
            row(
                "CRR",
                BEST,
                per_robot={"robot-1": cell([0.8, 0.9], 0.85 * scale, 0.07), "robot-2": SINGLE},
                momentary_success=[0.0, 0.2 * scale, 0.6 * scale, 0.9 * scale],
            ),
            row(
                "BC",
                PLAIN,
                per_robot={"robot-1": EMPTY, "robot-3": cell([0.4, 0.5], 0.45, 0.07)},
                momentary_success=[0.0, 0.1, 0.3],
            ),
        ],
        robots=["robot-1", "robot-2", "robot-3"],
    )


def test_momentary_success_png() -> None:
    png = momentary_success_png(robot_board(1.0))
    assert decoded(png) == EXPECTED_SHAPE
    assert png != momentary_success_png(robot_board(0.5))


def test_success_per_robot_png() -> None:
    png = success_per_robot_png(robot_board(1.0))
    assert decoded(png) == EXPECTED_SHAPE
    assert png != success_per_robot_png(robot_board(0.5))


def test_normalised_png() -> None:
    png = normalised_png(task_table())
    assert decoded(png) == EXPECTED_SHAPE
    other = task_table().model_copy(update={"normalised": {"CRR": 0.7, "BC": 1.2}})
    assert png != normalised_png(other)


def test_plots_are_deterministic() -> None:
    assert momentary_success_png(robot_board(1.0)) == momentary_success_png(robot_board(1.0))


def test_empty_plots_are_valid_pngs() -> None:
    empty = board([])
    no_curves = board([row("CRR", BEST)], robots=["robot-1"])
    no_normalised = task_table().model_copy(update={"normalised": {"CRR": None, "BC": None}})
    pngs = [
        momentary_success_png(empty),
        momentary_success_png(no_curves),
        success_per_robot_png(empty),
        success_per_robot_png(no_curves),
        normalised_png(no_normalised),
    ]
    for png in pngs:
        assert decoded(png) == EXPECTED_SHAPE
    # an empty figure differs from a drawn one: its "no data" text, no axes
    assert pngs[1] != momentary_success_png(robot_board(1.0))


def test_plots_leave_pyplot_alone() -> None:
    """The figures never go through pyplot (whose figures are global state shared by
    the server's threads): drawing all three in a fresh interpreter does not import it."""
    script = textwrap.dedent(
        """
        import sys
        import test_leaderboard_export as t
        t.momentary_success_png(t.robot_board(1.0))
        t.success_per_robot_png(t.robot_board(1.0))
        t.normalised_png(t.task_table())
        assert "matplotlib" in sys.modules
        assert "matplotlib.pyplot" not in sys.modules, "pyplot was imported"
        """
    )
    tests_dir = __file__.rsplit("/", 1)[0]
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tests_dir, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr


def test_plots_drawn_from_threads_at_once_are_the_same() -> None:
    """The server draws from its worker threads: figures drawn at once are the figures
    drawn one by one."""
    boards = [robot_board(scale) for scale in (1.0, 0.8, 0.6, 0.4)]
    expected = [success_per_robot_png(b) for b in boards]
    with ThreadPoolExecutor(max_workers=len(boards)) as pool:
        assert list(pool.map(success_per_robot_png, boards)) == expected
