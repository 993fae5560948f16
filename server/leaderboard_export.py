"""Text exports of a leaderboard (``LeaderboardPublic``: rows are algorithms) and of a
task's table (``TaskTablePublic``: the paper's layout, rows are datasets, columns the
'data' value and then the algorithms): CSV, Markdown and LaTeX.

Every export states how its numbers were made (``method_note``: the std's ddof and
whom Welch's test compares the best with). CSV is for machines: one row per algorithm
(per dataset for the task table), plain numbers, no formatting. Markdown renders in
GitHub; LaTeX is a complete booktabs ``tabular`` in the paper's cell style,
``\\( 0.84 \\pm 0.06 \\)$^{*}$``, bold in math bold.
"""

from __future__ import annotations

import csv
import enum
import io
import re
from collections.abc import Callable, Sequence

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    Comparison,
    LeaderboardCell,
    LeaderboardMetric,
    LeaderboardPublic,
    TaskTablePublic,
)

from .leaderboard_stats import ONE_STAR_P, TWO_STARS_P


class ExportFormat(enum.StrEnum):
    CSV = "csv"
    MARKDOWN = "markdown"
    LATEX = "latex"


#: success rates are fractions: two decimals tell 0.84 from 0.86
SUCCESS_DECIMALS = 2
#: returns are in the hundreds or thousands: a decimal is noise
RETURN_DECIMALS = 0
NORMALISED_DECIMALS = 2

METRIC_DECIMALS = {
    LeaderboardMetric.SUCCESS: SUCCESS_DECIMALS,
    LeaderboardMetric.RETURN: RETURN_DECIMALS,
}
METRIC_HEADERS = {LeaderboardMetric.SUCCESS: "Success rate", LeaderboardMetric.RETURN: "Return"}
COMPARED_WITH = {
    Comparison.ALL_OTHERS: "all other algorithms",
    Comparison.SECOND_BEST: "the second best",
}
#: the text of a cell without a value
MISSING_MARKDOWN = "–"
MISSING_LATEX = "--"
#: the first row of a leaderboard, the last of a task table
DATA_LABEL = "data"
NORMALISED_LABEL = "normalised"
#: the LaTeX export's first line, before the note
LATEX_CAPTION_COMMENT = "% caption: "


def _one_line(text: str) -> str:
    """A note on one line: CSV's comment and LaTeX's end at a line break."""
    return " ".join(text.split())


def _method_note(
    ddof: int,
    comparison: Comparison,
    *,
    plus_minus: str,
    stars: Callable[[int], str],
    p_below: Callable[[float], str],
    t_test: str,
) -> str:
    """The note in one wording, its symbols in each format's markup."""
    return (
        f"mean {plus_minus} std over seeds (ddof={ddof}); "
        f"{stars(1)} {p_below(ONE_STAR_P)}, {stars(2)} {p_below(TWO_STARS_P)}, "
        f"Welch's {t_test} against {COMPARED_WITH[comparison]}"
    )


def method_note(ddof: int, comparison: Comparison) -> str:
    """How the numbers were made, in plain text (CSV's comment line), e.g. "mean ± std
    over seeds (ddof=1); * p < 0.05, ** p < 0.01, Welch's t-test against the second
    best"."""
    return _method_note(
        ddof,
        comparison,
        plus_minus="±",
        stars=lambda n: "*" * n,
        p_below=lambda p: f"p < {p:g}",
        t_test="t-test",
    )


def _method_note_markdown(ddof: int, comparison: Comparison) -> str:
    return _method_note(
        ddof,
        comparison,
        plus_minus="±",
        stars=lambda n: "\\*" * n,
        p_below=lambda p: f"p < {p:g}",
        t_test="t-test",
    )


def _method_note_latex(ddof: int, comparison: Comparison) -> str:
    return _method_note(
        ddof,
        comparison,
        plus_minus=r"\( \pm \)",
        stars=_latex_stars,
        p_below=lambda p: rf"\( p < {p:g} \)",
        t_test=r"\( t \)-test",
    )


# -- numbers --------------------------------------------------------------------------


def format_number(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    # -0.001 rounds to "-0.00": a sign on zero reads as a real difference
    if text.startswith("-") and float(text) == 0:
        return text[1:]
    return text


def _mean_pm_std(cell: LeaderboardCell, decimals: int, plus_minus: str) -> str | None:
    if cell.mean is None:
        return None
    text = format_number(cell.mean, decimals)
    if cell.std is not None:
        text += f" {plus_minus} {format_number(cell.std, decimals)}"
    return text


def _optional(value: float | None, decimals: int, missing: str) -> str:
    return missing if value is None else format_number(value, decimals)


# -- Markdown -------------------------------------------------------------------------

_MARKDOWN_SPECIAL = re.compile(r"([\\`*_\[\]<>|#])")


def escape_markdown(text: str) -> str:
    """``text`` shown literally in a GitHub table cell (no emphasis, no column break)."""
    return _MARKDOWN_SPECIAL.sub(r"\\\1", _one_line(text))


def markdown_cell(cell: LeaderboardCell | None, decimals: int) -> str:
    """``**0.84 ± 0.06** \\*\\*``: bold for the best, escaped stars after it."""
    text = None if cell is None else _mean_pm_std(cell, decimals, "±")
    if cell is None or text is None:
        return MISSING_MARKDOWN
    if cell.bold:
        text = f"**{text}**"
    if cell.stars:
        text += " " + "\\*" * cell.stars
    return text


def _markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]], note: str) -> str:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join([":---"] + [":---:"] * (len(header) - 1)) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n\n" + _one_line(note) + "\n"


# -- LaTeX ----------------------------------------------------------------------------

_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}
_LATEX_SPECIAL_PATTERN = re.compile("|".join(re.escape(char) for char in _LATEX_SPECIAL))


def escape_latex(text: str) -> str:
    """``text`` typeset literally in LaTeX's text mode."""
    # a blank line would end the paragraph inside the tabular
    return _LATEX_SPECIAL_PATTERN.sub(lambda match: _LATEX_SPECIAL[match.group()], _one_line(text))


def _latex_stars(stars: int) -> str:
    return f"$^{{{'*' * stars}}}$" if stars else ""


def latex_cell(cell: LeaderboardCell | None, decimals: int) -> str:
    """``\\( 0.84 \\pm 0.06 \\)$^{*}$``, bold as ``\\( \\mathbf{0.84 \\pm 0.06} \\)``."""
    text = None if cell is None else _mean_pm_std(cell, decimals, r"\pm")
    if cell is None or text is None:
        return MISSING_LATEX
    if cell.bold:
        text = rf"\mathbf{{{text}}}"
    return rf"\( {text} \){_latex_stars(cell.stars)}"


def _latex_number(value: float | None, decimals: int) -> str:
    return MISSING_LATEX if value is None else rf"\( {format_number(value, decimals)} \)"


def _latex_tabular(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    note: str,
    final_rows: Sequence[Sequence[str]] = (),
) -> str:
    """A booktabs tabular; ``final_rows`` (the normalised row) below a rule of their own.
    ``note`` comes first, as a comment to paste into the caption: a line of its length
    under the table would widen it past the page."""
    n_columns = len(header)

    def line(cells: Sequence[str]) -> str:
        return " & ".join(cells) + r" \\"

    lines = [
        f"{LATEX_CAPTION_COMMENT}{_one_line(note)}",
        rf"\begin{{tabular}}{{l{'c' * (n_columns - 1)}}}",
        r"\toprule",
        line(header),
        r"\midrule",
        *(line(row) for row in rows),
    ]
    if final_rows:
        lines.append(r"\midrule")
        lines += [line(row) for row in final_rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


# -- CSV ------------------------------------------------------------------------------


def _csv_value(value: float | int | bool | str | None) -> str:
    """Plain machine-readable text: full float precision, lower-case booleans."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


#: a cell's columns, in this order (the task table prefixes them with the algorithm)
CELL_COLUMNS = ("mean", "std", "n_seeds", "bold", "stars", "p_value")


def _cell_fields(cell: LeaderboardCell | None) -> list[str]:
    if cell is None:
        return [""] * len(CELL_COLUMNS)
    values: list[float | int | bool | None] = [
        cell.mean,
        cell.std,
        len(cell.values),
        cell.bold,
        cell.stars,
        cell.p_value,
    ]
    return [_csv_value(value) for value in values]


def _csv_text(comment: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    buffer = io.StringIO()
    buffer.write(f"# {_one_line(comment)}\n")
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


# -- a leaderboard (rows are algorithms) ----------------------------------------------


def _leaderboard_note(board: LeaderboardPublic) -> str:
    source = f" ({board.data_source})" if board.data_source else ""
    return (
        f"{board.task} / {board.dataset} on robot set {board.robot_set}: "
        f"data is the dataset's own mean{source}; normalised is mean / data"
    )


def leaderboard_csv(board: LeaderboardPublic) -> str:
    """One row per algorithm. ``n_seeds`` counts the seeds with values (the mean's n),
    ``campaign_seeds`` the campaign's seeds; ``values`` are the per-seed values,
    ``;``-separated; ``data`` repeats the dataset's reference value on every row."""
    header = [
        "algorithm",
        "campaign",
        *CELL_COLUMNS,
        "values",
        "data",
        "data_source",
        "normalised",
        "campaign_seeds",
        "n_counted",
        "n_failed",
        "n_missing",
    ]
    rows = [
        [
            row.algorithm,
            row.campaign,
            *_cell_fields(row.cell),
            ";".join(repr(value) for value in row.cell.values),
            _csv_value(board.data),
            _csv_value(board.data_source),
            _csv_value(row.normalised),
            _csv_value(row.n_seeds),
            _csv_value(row.n_counted),
            _csv_value(row.n_failed),
            _csv_value(row.n_missing),
        ]
        for row in board.rows
    ]
    comment = f"{method_note(board.ddof, board.comparison)}; {_leaderboard_note(board)}"
    return _csv_text(comment, header, rows)


_LEADERBOARD_COUNT_HEADERS = ("Seeds", "Trials counted", "Failed", "Missing")


def leaderboard_markdown(board: LeaderboardPublic) -> str:
    """The 'data' row first, then one row per algorithm."""
    decimals = METRIC_DECIMALS[board.metric]
    header = ["Algorithm", METRIC_HEADERS[board.metric], "Normalised", *_LEADERBOARD_COUNT_HEADERS]
    rows = [[DATA_LABEL, _optional(board.data, decimals, MISSING_MARKDOWN)] + [""] * 5]
    rows += [
        [
            escape_markdown(row.algorithm),
            markdown_cell(row.cell, decimals),
            _optional(row.normalised, NORMALISED_DECIMALS, MISSING_MARKDOWN),
            row.seeds_text,
            str(row.n_counted),
            str(row.n_failed),
            str(row.n_missing),
        ]
        for row in board.rows
    ]
    note = (
        f"{_method_note_markdown(board.ddof, board.comparison)}; "
        f"{escape_markdown(_leaderboard_note(board))}"
    )
    return _markdown_table(header, rows, note)


def leaderboard_latex(board: LeaderboardPublic) -> str:
    """The 'data' row first, then one row per algorithm."""
    decimals = METRIC_DECIMALS[board.metric]
    header = ["Algorithm", METRIC_HEADERS[board.metric], "Normalised", *_LEADERBOARD_COUNT_HEADERS]
    rows = [[DATA_LABEL, _latex_number(board.data, decimals)] + [""] * 5]
    rows += [
        [
            escape_latex(row.algorithm),
            latex_cell(row.cell, decimals),
            _latex_number(row.normalised, NORMALISED_DECIMALS),
            row.seeds_text,
            str(row.n_counted),
            str(row.n_failed),
            str(row.n_missing),
        ]
        for row in board.rows
    ]
    note = (
        f"{_method_note_latex(board.ddof, board.comparison)}; "
        f"{escape_latex(_leaderboard_note(board))}"
    )
    return _latex_tabular(header, rows, note)


# -- a task's table (rows are datasets) -----------------------------------------------


def _task_table_note(table: TaskTablePublic) -> str:
    return (
        f"{table.task} on robot set {table.robot_set}: data is each dataset's own mean; "
        f"normalised is the mean over datasets of mean / data, "
        f"(k/n) where only k of the n datasets have both"
    )


def _normalised_text(table: TaskTablePublic, algorithm: str, missing: str) -> str:
    value = table.normalised.get(algorithm)
    if value is None:
        return missing
    text = format_number(value, NORMALISED_DECIMALS)
    over = table.normalised_over.get(algorithm, 0)
    if over < len(table.rows):
        text += f" ({over}/{len(table.rows)})"
    return text


def task_table_csv(table: TaskTablePublic) -> str:
    """One row per dataset; each algorithm's cell in the columns ``ALGORITHM:mean``,
    ``ALGORITHM:std``, ... (a name has no ``:``), empty where it has no campaign.
    The normalised values are not repeated here: they follow from the means and
    ``data``."""
    header = ["dataset", "data", "data_source"]
    header += [f"{algorithm}:{column}" for algorithm in table.algorithms for column in CELL_COLUMNS]
    rows = []
    for row in table.rows:
        fields = [row.dataset, _csv_value(row.data), _csv_value(row.data_source)]
        for algorithm in table.algorithms:
            fields += _cell_fields(row.cells.get(algorithm))
        rows.append(fields)
    comment = f"{method_note(table.ddof, table.comparison)}; {_task_table_note(table)}"
    return _csv_text(comment, header, rows)


def task_table_markdown(table: TaskTablePublic) -> str:
    """Rows datasets, columns 'data' then the algorithms, a final normalised row."""
    decimals = METRIC_DECIMALS[table.metric]
    header = ["Dataset", DATA_LABEL, *(escape_markdown(name) for name in table.algorithms)]
    rows = [
        [
            escape_markdown(row.dataset),
            _optional(row.data, decimals, MISSING_MARKDOWN),
            *(markdown_cell(row.cells.get(name), decimals) for name in table.algorithms),
        ]
        for row in table.rows
    ]
    rows.append(
        [
            NORMALISED_LABEL,
            "",
            *(_normalised_text(table, name, MISSING_MARKDOWN) for name in table.algorithms),
        ]
    )
    note = (
        f"{_method_note_markdown(table.ddof, table.comparison)}; "
        f"{escape_markdown(_task_table_note(table))}"
    )
    return _markdown_table(header, rows, note)


def task_table_latex(table: TaskTablePublic) -> str:
    """Rows datasets, columns 'data' then the algorithms, the normalised row under a
    rule of its own."""
    decimals = METRIC_DECIMALS[table.metric]
    header = ["Dataset", DATA_LABEL, *(escape_latex(name) for name in table.algorithms)]
    rows = [
        [
            escape_latex(row.dataset),
            _latex_number(row.data, decimals),
            *(latex_cell(row.cells.get(name), decimals) for name in table.algorithms),
        ]
        for row in table.rows
    ]
    normalised = [
        NORMALISED_LABEL,
        "",
        *(_normalised_text(table, name, MISSING_LATEX) for name in table.algorithms),
    ]
    note = (
        f"{_method_note_latex(table.ddof, table.comparison)}; "
        f"{escape_latex(_task_table_note(table))}"
    )
    return _latex_tabular(header, rows, note, final_rows=[normalised])


# -- one entry point ------------------------------------------------------------------

_LEADERBOARD_EXPORTS: dict[ExportFormat, Callable[[LeaderboardPublic], str]] = {
    ExportFormat.CSV: leaderboard_csv,
    ExportFormat.MARKDOWN: leaderboard_markdown,
    ExportFormat.LATEX: leaderboard_latex,
}
_TASK_TABLE_EXPORTS: dict[ExportFormat, Callable[[TaskTablePublic], str]] = {
    ExportFormat.CSV: task_table_csv,
    ExportFormat.MARKDOWN: task_table_markdown,
    ExportFormat.LATEX: task_table_latex,
}


def export(board: LeaderboardPublic | TaskTablePublic, fmt: ExportFormat) -> str:
    """``board`` as text in ``fmt``."""
    if isinstance(board, LeaderboardPublic):
        return _LEADERBOARD_EXPORTS[fmt](board)
    return _TASK_TABLE_EXPORTS[fmt](board)
