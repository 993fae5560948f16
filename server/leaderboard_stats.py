"""The leaderboard's statistics, free of the database: one comparison group's cells
(mean ± std over seeds, the best in bold, Welch's stars), the normalised view and the
pooled momentary-success curves.

A *comparison group* is the algorithms compared with each other: those of one dataset
(a leaderboard, or a row of the task table) or those of one robot (the per-robot view).
Higher is better for both metrics (success rate and return).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DEFAULT_DDOF,
    Comparison,
    LeaderboardCell,
)

#: p below this earns one star (``*``) ...
ONE_STAR_P = 0.05
#: ... and below this two (``**``)
TWO_STARS_P = 0.01
#: Welch's test needs a variance estimate on each side
MIN_VALUES_FOR_TEST = 2
#: means this close are a tie: a seed order changes a mean in its last bits only
TIE_REL_TOL = 1e-9
TIE_ABS_TOL = 1e-12


def stars_for(p_value: float | None) -> int:
    """0, 1 or 2 stars for a p-value (0 without a test)."""
    if p_value is None:
        return 0
    if p_value < TWO_STARS_P:
        return 2
    if p_value < ONE_STAR_P:
        return 1
    return 0


def welch_p_value(best: Sequence[float], other: Sequence[float]) -> float | None:
    """The two-sided p-value of Welch's t-test (unequal variances) between two groups
    of per-seed values, from ``scipy.stats.ttest_ind(equal_var=False)``.

    None where there is no test: a side with fewer than ``MIN_VALUES_FOR_TEST`` values,
    or scipy's NaN (both sides constant and equal). Two constant sides with different
    means are perfectly separated: scipy says p = 0.
    """
    return welch_p_values(best, [other])[0]


def welch_p_values(best: Sequence[float], others: Sequence[Sequence[float]]) -> list[float | None]:
    """``welch_p_value`` of ``best`` against each of ``others``, in their order.

    The others with the same number of values go to scipy as one 2-D array (a call per
    pair costs 15 times as much; the leaderboard makes a group per dataset and robot)."""
    p_values: list[float | None] = [None] * len(others)
    if len(best) < MIN_VALUES_FOR_TEST:
        return p_values
    by_length: dict[int, list[int]] = {}
    for index, other in enumerate(others):
        if len(other) >= MIN_VALUES_FOR_TEST:
            by_length.setdefault(len(other), []).append(index)
    best_row = np.asarray(best, dtype=float)[np.newaxis, :]
    for indices in by_length.values():
        batch = np.asarray([others[index] for index in indices], dtype=float)
        # scipy warns of "precision loss" whenever a side is constant (every seed
        # succeeding is common), and its answer is still right; the warning would only
        # fill the server's log. catch_warnings is process-wide: a concurrent caller may
        # at worst keep this filter, which hides RuntimeWarnings only.
        # imported here: scipy.stats takes ~1.2 s to import, which every start of the
        # API would pay (a restart after a crash too) for the first leaderboard's sake
        from scipy import stats

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = stats.ttest_ind(best_row, batch, axis=1, equal_var=False)
        for index, p_value in zip(indices, np.atleast_1d(result.pvalue), strict=True):
            p_values[index] = None if math.isnan(p_value) else float(p_value)
    return p_values


def _is_tie(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=TIE_REL_TOL, abs_tol=TIE_ABS_TOL)


def _mean_std(values: Sequence[float], ddof: int) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    array = np.asarray(values, dtype=float)
    mean = float(np.mean(array))
    std = float(np.std(array, ddof=ddof)) if len(values) >= ddof + 1 else None
    return mean, std


def _compared_with(best: str, means: Mapping[str, float], comparison: Comparison) -> list[str]:
    """The algorithms the best must beat for its star."""
    others = {name: mean for name, mean in means.items() if name != best}
    if comparison is Comparison.ALL_OTHERS or not others:
        return list(others)
    second = max(others.values())
    # several algorithms tied for second: the best must beat each of them
    return [name for name, mean in others.items() if _is_tie(mean, second)]


def score_group(
    values: Mapping[str, Sequence[float]],
    comparison: Comparison,
    ddof: int = DEFAULT_DDOF,
) -> dict[str, LeaderboardCell]:
    """Each algorithm's cell in one comparison group, keyed (and ordered) as ``values``.

    ``values`` holds each algorithm's per-seed values (success rate or return), in seed
    order. A cell's ``mean`` is None without values, its ``std`` (numpy, with ``ddof``)
    None with fewer than ``ddof + 1`` values. The highest mean is bold; means equal up
    to rounding (``TIE_REL_TOL``) are all bold.

    Only the best cell gets a ``p_value`` and ``stars``: Welch's t-test of its values
    against each compared algorithm (``welch_p_value``), and the largest of those p,
    since the best must beat every one of them. ``Comparison.ALL_OTHERS`` compares it
    with every other algorithm that has values, ``Comparison.SECOND_BEST`` with the one
    of the second highest mean (with each one tied for second). Stars: 2 if p <
    ``TWO_STARS_P``, 1 if p < ``ONE_STAR_P``, else 0.

    No test (``p_value`` None, 0 stars) when:

    - the best is tied (several bold cells): no algorithm is better;
    - there is no other algorithm with values;
    - the best, or any compared algorithm, has fewer than ``MIN_VALUES_FOR_TEST``
      values (a single seed has no variance to test with);
    - scipy's p is NaN for any compared algorithm (both sides constant and equal).

    Raises ValueError for a negative ``ddof`` or a value that is not finite.
    """
    if ddof < 0:
        raise ValueError(f"ddof must be >= 0, not {ddof}")
    per_seed = {name: [float(v) for v in seq] for name, seq in values.items()}
    for name, seq in per_seed.items():
        if not all(math.isfinite(v) for v in seq):
            raise ValueError(f"{name}: every per-seed value must be finite: {seq}")
    summaries = {name: _mean_std(seq, ddof) for name, seq in per_seed.items()}
    means = {name: mean for name, (mean, _) in summaries.items() if mean is not None}

    bold: set[str] = set()
    p_value: float | None = None
    if means:
        top = max(means.values())
        bold = {name for name, mean in means.items() if _is_tie(mean, top)}
        if len(bold) == 1:
            (best,) = bold
            p_value = _largest_p(per_seed, best, _compared_with(best, means, comparison))

    cells: dict[str, LeaderboardCell] = {}
    for name, (mean, std) in summaries.items():
        # p_value is set only when one cell is bold
        cell_p = p_value if name in bold else None
        cells[name] = LeaderboardCell(
            values=per_seed[name],
            mean=mean,
            std=std,
            bold=name in bold,
            stars=stars_for(cell_p),
            p_value=cell_p,
        )
    return cells


def _largest_p(
    per_seed: Mapping[str, Sequence[float]], best: str, compared: Sequence[str]
) -> float | None:
    if not compared:
        return None
    p_values = welch_p_values(per_seed[best], [per_seed[name] for name in compared])
    if any(p_value is None for p_value in p_values):
        return None
    return max(p for p in p_values if p is not None)


# -- the normalised view -------------------------------------------------------------


def normalise(mean: float | None, reference: float | None) -> float | None:
    """An algorithm's mean relative to its dataset's own mean (the 'data' value).

    None without either, or for a reference of 0 (nothing to compare with)."""
    if mean is None or reference is None or reference == 0:
        return None
    return mean / reference


def average_normalised(per_dataset: Mapping[str, float | None]) -> tuple[float | None, int]:
    """The mean of one algorithm's normalised values over a task's datasets that have
    one, and how many do (None, 0 when none does)."""
    present = [value for value in per_dataset.values() if value is not None]
    if not present:
        return None, 0
    return float(np.mean(present)), len(present)


# -- momentary success ---------------------------------------------------------------


def pool_curves(curves: Sequence[tuple[Sequence[float], int]]) -> list[float]:
    """Several trials' momentary-success curves pooled into one, bin by bin.

    Each curve comes with its number of episodes: a bin's value is the mean of the
    curves' values weighted by their episodes, over the curves that reach that bin (a
    shorter curve is left out of the bins it lacks). Curves of 0 episodes count for
    nothing; the result is as long as the longest curve with episodes.

    Raises ValueError for a negative number of episodes.
    """
    weighted_sums: list[float] = []
    weights: list[int] = []
    for curve, n_episodes in curves:
        if n_episodes < 0:
            raise ValueError(f"a curve's number of episodes must be >= 0, not {n_episodes}")
        if n_episodes == 0:
            continue
        for index, value in enumerate(curve):
            if index == len(weights):
                weighted_sums.append(0.0)
                weights.append(0)
            weighted_sums[index] += float(value) * n_episodes
            weights[index] += n_episodes
    return [total / weight for total, weight in zip(weighted_sums, weights, strict=True)]
