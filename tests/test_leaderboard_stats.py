"""The leaderboard's statistics (``server/leaderboard_stats.py``) against hand-computed
cases: mean and std over seeds (ddof=1), Welch's p-values as scipy gives them, the bold
cell and its stars for both comparisons, and the cases without a test."""

from __future__ import annotations

import math

import pytest
from scipy import stats

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DEFAULT_DDOF,
    Comparison,
)
from trifinger_cluster.server.leaderboard_stats import (
    average_normalised,
    normalise,
    pool_curves,
    score_group,
    stars_for,
    welch_p_value,
    welch_p_values,
)

# Five algorithms, five seeds each: per-seed success rates.
A = [0.8, 0.9, 0.85, 0.95, 0.9]
B = [0.7, 0.75, 0.8, 0.7, 0.65]
C = [0.5, 0.6, 0.55, 0.45, 0.4]
D = [0.2, 0.3, 0.25, 0.2, 0.3]
E = [0.0, 0.1, 0.05, 0.0, 0.1]
FIVE = {"A": A, "B": B, "C": C, "D": D, "E": E}

#: scipy warns when a side is constant; score_group silences it, these tests call scipy too
SCIPY_PRECISION_WARNING = pytest.mark.filterwarnings("ignore:Precision loss:RuntimeWarning")


def welch_by_hand(mean_a: float, var_a: float, mean_b: float, var_b: float, n: int) -> float:
    """Welch's two-sided p for two groups of n values, from the t distribution (the
    Welch-Satterthwaite degrees of freedom), to check the p scipy's ttest_ind gives."""
    se2_a, se2_b = var_a / n, var_b / n
    t = (mean_a - mean_b) / math.sqrt(se2_a + se2_b)
    df = (se2_a + se2_b) ** 2 / (se2_a**2 / (n - 1) + se2_b**2 / (n - 1))
    return float(2 * stats.t.sf(abs(t), df))


def test_the_default_std_is_the_sample_std() -> None:
    assert DEFAULT_DDOF == 1


def test_five_algorithms_five_seeds_mean_and_std_by_hand() -> None:
    cells = score_group(FIVE, Comparison.ALL_OTHERS)
    assert list(cells) == ["A", "B", "C", "D", "E"]
    # A: sum 0.8+0.9+0.85+0.95+0.9 = 4.4, mean 0.88; deviations -0.08, 0.02, -0.03,
    # 0.07, 0.02; squares 0.0064+0.0004+0.0009+0.0049+0.0004 = 0.013; / (5-1)
    assert cells["A"].mean == pytest.approx(0.88, abs=1e-12)
    assert cells["A"].std == pytest.approx(math.sqrt(0.013 / 4), abs=1e-12)
    # B: sum 3.6, mean 0.72; deviations -0.02, 0.03, 0.08, -0.02, -0.07; squares sum 0.013
    assert cells["B"].mean == pytest.approx(0.72, abs=1e-12)
    assert cells["B"].std == pytest.approx(math.sqrt(0.013 / 4), abs=1e-12)
    # C: sum 2.5, mean 0.5; deviations 0, 0.1, 0.05, -0.05, -0.1; squares sum 0.025
    assert cells["C"].mean == pytest.approx(0.5, abs=1e-12)
    assert cells["C"].std == pytest.approx(math.sqrt(0.025 / 4), abs=1e-12)
    # D: sum 1.25, mean 0.25; deviations ±0.05 four times and 0; squares sum 0.01
    assert cells["D"].mean == pytest.approx(0.25, abs=1e-12)
    assert cells["D"].std == pytest.approx(math.sqrt(0.01 / 4), abs=1e-12)
    # E: sum 0.25, mean 0.05; the same deviations as D
    assert cells["E"].mean == pytest.approx(0.05, abs=1e-12)
    assert cells["E"].std == pytest.approx(0.05, abs=1e-12)
    assert all(cells[name].values == FIVE[name] for name in FIVE)


def test_five_algorithms_the_best_is_bold_with_two_stars_against_all_others() -> None:
    cells = score_group(FIVE, Comparison.ALL_OTHERS)
    assert [name for name, cell in cells.items() if cell.bold] == ["A"]
    # the largest p over the four comparisons is against the closest, B
    p_values = [stats.ttest_ind(A, FIVE[name], equal_var=False).pvalue for name in "BCDE"]
    assert cells["A"].p_value == max(p_values)
    assert cells["A"].p_value == stats.ttest_ind(A, B, equal_var=False).pvalue
    # A vs B by hand: t = 0.16 / sqrt(2 * 0.00325 / 5), df = 8 (equal variances and n)
    assert cells["A"].p_value == pytest.approx(welch_by_hand(0.88, 0.00325, 0.72, 0.00325, 5))
    assert cells["A"].p_value < 0.01
    assert cells["A"].stars == 2
    for name in "BCDE":
        assert (cells[name].stars, cells[name].p_value) == (0, None)


def test_five_algorithms_second_best_compares_with_b_only() -> None:
    cells = score_group(FIVE, Comparison.SECOND_BEST)
    assert cells["A"].p_value == stats.ttest_ind(A, B, equal_var=False).pvalue
    assert cells["A"].stars == 2
    assert [name for name, cell in cells.items() if cell.bold] == ["A"]


# A close second (one star against it) and a scattered third the best cannot beat
CLOSE_SECOND = [0.75, 0.8, 0.85, 0.75, 0.7]
SCATTERED = [0.0, 1.0, 0.2, 0.9, 0.4]


def test_a_star_against_the_second_best_but_none_against_all_others() -> None:
    group = {"best": A, "second": CLOSE_SECOND, "scattered": SCATTERED}
    # best vs second by hand: means 0.88 and 0.77, both variances 0.013 / 4
    p_second = stats.ttest_ind(A, CLOSE_SECOND, equal_var=False).pvalue
    assert p_second == pytest.approx(welch_by_hand(0.88, 0.00325, 0.77, 0.00325, 5))
    assert 0.01 < p_second < 0.05
    p_scattered = stats.ttest_ind(A, SCATTERED, equal_var=False).pvalue
    assert p_scattered > 0.05

    second_best = score_group(group, Comparison.SECOND_BEST)
    assert second_best["best"].bold
    assert second_best["best"].p_value == p_second
    assert second_best["best"].stars == 1

    all_others = score_group(group, Comparison.ALL_OTHERS)
    assert all_others["best"].bold
    assert all_others["best"].p_value == p_scattered
    assert all_others["best"].stars == 0
    for scored in (second_best, all_others):
        assert not scored["second"].bold and not scored["scattered"].bold
        assert scored["second"].stars == scored["scattered"].stars == 0


def test_a_tie_for_the_best_is_all_bold_without_a_test() -> None:
    # the same mean in a different seed order (0.9+0.8+0.85 = 2.55 either way)
    group = {"one": [0.9, 0.8, 0.85], "other": [0.85, 0.9, 0.8], "worse": [0.1, 0.2, 0.15]}
    # ... up to the last bit of the floats: a tie all the same
    assert sum(group["one"]) != sum(group["other"])
    for comparison in Comparison:
        cells = score_group(group, comparison)
        assert cells["one"].bold and cells["other"].bold and not cells["worse"].bold
        assert all(cell.stars == 0 and cell.p_value is None for cell in cells.values())


def test_a_tie_for_second_compares_the_best_with_each() -> None:
    tied_a = [0.7, 0.75, 0.8]  # mean 0.75
    tied_b = [0.6, 0.75, 0.9]  # mean 0.75, more scattered: the larger p
    best = [0.9, 0.95, 1.0]
    cells = score_group({"best": best, "a": tied_a, "b": tied_b}, Comparison.SECOND_BEST)
    p_a = stats.ttest_ind(best, tied_a, equal_var=False).pvalue
    p_b = stats.ttest_ind(best, tied_b, equal_var=False).pvalue
    assert p_b > p_a
    assert cells["best"].p_value == p_b
    assert cells["best"].stars == stars_for(p_b)


def test_a_single_seed_best_is_bold_without_a_test() -> None:
    cells = score_group({"single": [0.99], "other": B}, Comparison.ALL_OTHERS)
    assert cells["single"].bold
    assert cells["single"].mean == 0.99
    # one value has no sample std (ddof=1 needs two)
    assert cells["single"].std is None
    assert (cells["single"].stars, cells["single"].p_value) == (0, None)


def test_a_single_seed_other_stops_the_test_against_all_others_only() -> None:
    group = {"best": A, "second": B, "single": [0.1]}
    all_others = score_group(group, Comparison.ALL_OTHERS)
    assert all_others["best"].bold
    assert (all_others["best"].stars, all_others["best"].p_value) == (0, None)
    # the second best has five seeds: the single seed is not compared
    second_best = score_group(group, Comparison.SECOND_BEST)
    assert second_best["best"].p_value == stats.ttest_ind(A, B, equal_var=False).pvalue
    assert second_best["best"].stars == 2


@SCIPY_PRECISION_WARNING
def test_constant_values_are_perfectly_separated() -> None:
    # every seed of the best succeeds, every seed of the other fails: scipy's t is
    # infinite, p is 0
    cells = score_group({"always": [1.0] * 5, "never": [0.0] * 5}, Comparison.ALL_OTHERS)
    assert cells["always"].std == 0.0 and cells["never"].std == 0.0
    assert cells["always"].p_value == stats.ttest_ind([1.0] * 5, [0.0] * 5, equal_var=False).pvalue
    assert cells["always"].p_value == 0.0
    assert cells["always"].stars == 2


@SCIPY_PRECISION_WARNING
def test_constant_equal_values_have_no_test() -> None:
    assert math.isnan(stats.ttest_ind([0.5] * 3, [0.5] * 3, equal_var=False).pvalue)
    assert welch_p_value([0.5] * 3, [0.5] * 3) is None
    cells = score_group({"a": [0.5] * 3, "b": [0.5] * 3}, Comparison.SECOND_BEST)
    assert cells["a"].bold and cells["b"].bold
    assert cells["a"].p_value is None and cells["b"].p_value is None


def test_welch_p_value_needs_two_values_a_side() -> None:
    assert welch_p_value([0.5], [0.1, 0.2]) is None
    assert welch_p_value([0.5, 0.6], [0.1]) is None
    assert welch_p_value([0.5, 0.6], [0.1, 0.2]) == pytest.approx(
        stats.ttest_ind([0.5, 0.6], [0.1, 0.2], equal_var=False).pvalue
    )


def test_welch_p_values_batched_equal_scipys_pairs() -> None:
    """Others of different lengths, batched by length: each p as scipy gives it for
    the pair alone, None for a single value."""
    others = [B, [0.1, 0.3, 0.2], C, [0.5], [0.6, 0.65, 0.9]]
    p_values = welch_p_values(A, others)
    for other, p_value in zip(others, p_values, strict=True):
        if len(other) < 2:
            assert p_value is None
        else:
            assert p_value == stats.ttest_ind(A, other, equal_var=False).pvalue
    assert welch_p_values([0.5], others) == [None] * len(others)
    assert welch_p_values(A, []) == []


def test_all_others_of_different_lengths() -> None:
    group = {"best": A, "three": [0.5, 0.7, 0.6], "five": B}
    cells = score_group(group, Comparison.ALL_OTHERS)
    expected = max(stats.ttest_ind(A, group[n], equal_var=False).pvalue for n in ("three", "five"))
    assert cells["best"].p_value == expected


def test_no_other_algorithm_no_test() -> None:
    cells = score_group({"alone": A, "empty": []}, Comparison.ALL_OTHERS)
    assert cells["alone"].bold
    assert (cells["alone"].stars, cells["alone"].p_value) == (0, None)
    assert cells["empty"].values == []
    assert cells["empty"].mean is None and cells["empty"].std is None
    assert not cells["empty"].bold


def test_no_values_at_all() -> None:
    cells = score_group({"a": [], "b": []}, Comparison.ALL_OTHERS)
    assert not any(cell.bold for cell in cells.values())
    assert score_group({}, Comparison.ALL_OTHERS) == {}


def test_higher_returns_are_better_also_below_zero() -> None:
    cells = score_group(
        {"less bad": [-10.0, -12.0], "bad": [-500.0, -520.0]}, Comparison.ALL_OTHERS
    )
    assert cells["less bad"].bold and not cells["bad"].bold


def test_ddof_zero_is_the_population_std() -> None:
    cells = score_group({"a": [0.0, 1.0], "b": [0.5]}, Comparison.ALL_OTHERS, ddof=0)
    # mean 0.5, squared deviations 0.25 + 0.25 over n = 2
    assert cells["a"].std == pytest.approx(0.5)
    assert cells["b"].std == 0.0
    with pytest.raises(ValueError, match="ddof"):
        score_group({"a": A}, Comparison.ALL_OTHERS, ddof=-1)


def test_values_must_be_finite() -> None:
    with pytest.raises(ValueError, match="finite"):
        score_group({"a": [0.5, math.nan]}, Comparison.ALL_OTHERS)


@pytest.mark.parametrize(
    ("p_value", "stars"),
    [(None, 0), (0.0, 2), (0.0099, 2), (0.01, 1), (0.0499, 1), (0.05, 0), (0.7, 0)],
)
def test_stars_thresholds(p_value: float | None, stars: int) -> None:
    assert stars_for(p_value) == stars


def test_normalise() -> None:
    assert normalise(0.6, 0.8) == pytest.approx(0.75)
    assert normalise(None, 0.8) is None
    assert normalise(0.6, None) is None
    assert normalise(0.6, 0.0) is None
    assert normalise(0.0, 0.5) == 0.0


def test_average_normalised() -> None:
    # (0.75 + 1.25) / 2 over the two datasets with a value
    assert average_normalised({"x": 0.75, "y": None, "z": 1.25}) == (pytest.approx(1.0), 2)
    assert average_normalised({"x": None}) == (None, 0)
    assert average_normalised({}) == (None, 0)


def test_pool_curves_weights_by_episodes() -> None:
    # bin 0: (1.0*2 + 0.0*6) / 8 = 0.25; bin 1: (0.5*2 + 1.0*6) / 8 = 0.875;
    # bin 2 only the longer curve: 1.0
    pooled = pool_curves([([1.0, 0.5], 2), ([0.0, 1.0, 1.0], 6)])
    assert pooled == pytest.approx([0.25, 0.875, 1.0])


def test_pool_curves_edge_cases() -> None:
    assert pool_curves([]) == []
    # a curve of no episodes counts for nothing, however long
    assert pool_curves([([0.5], 4), ([1.0, 1.0, 1.0], 0)]) == [0.5]
    with pytest.raises(ValueError, match="episodes"):
        pool_curves([([0.5], -1)])
