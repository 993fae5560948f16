"""Leaderboards through the real HTTP API (``/api/v1/leaderboards``, the dataset reference
``/api/v1/datasets/{task}/{dataset}/reference``), built from campaigns that ran on fake
robots (``test_campaigns_server``'s helpers): the per-seed values by hand (episode-
weighted over a seed's trials), mean ± std over seeds (ddof=1), bold and Welch's stars
as ``scipy.stats.ttest_ind(equal_var=False)`` gives them for both comparisons, the
per-robot view, the pooled momentary-success curve, the 'data' column and the
normalised view, which campaign is an algorithm's row, hold-out robot sets, the task
table, the index, the exports and the plots.

The real app on SQLite and PostgreSQL (``server_fixtures``).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import numpy as np
import pytest
import server_fixtures as sf
from httpx import Response
from scipy import stats
from server_fixtures import API, Cluster, UserHandle, Worker
from test_campaigns_server import (
    WAIT_S,
    action,
    age_wait,
    create_ok,
    define_robot_set,
    get_campaign,
    operator_robot_action,
    results,
    run_campaign,
    trial_jobs,
)

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Role

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BOARD = f"{API}/leaderboards/push/real-expert"

Outcome = dict[tuple[int, str], dict[str, Any] | JobStatus]

# Three algorithms, three seeds, two robots. A seed's value is the mean over its
# trials' episodes: CRR's seed 1 has 6 episodes at 0.875 on r1 and 2 at 0.625 on r2,
# (6 * 0.875 + 2 * 0.625) / 8 = 0.8125, not the trials' plain mean 0.75.
CRR_TRIALS: Outcome = {
    (0, "r1"): results(1.0, curve=[0.0, 0.5, 1.0]),
    (0, "r2"): results(0.5, curve=[0.0, 0.25]),
    (1, "r1"): results(0.875, n_episodes=6, curve=[0.5, 0.5, 0.5]),
    (1, "r2"): results(0.625, n_episodes=2, curve=[1.0, 1.0, 1.0]),
    (2, "r1"): results(0.875),
    (2, "r2"): results(0.875),
}
BC_TRIALS: Outcome = {
    (0, "r1"): results(0.5),
    (0, "r2"): results(0.5),
    (1, "r1"): results(0.625),
    (1, "r2"): results(0.5),
    (2, "r1"): results(0.75),
    (2, "r2"): results(0.5),
}
# IQL's seed 1 crashed on r1: the seed's value is its r2 trial alone, not (0 + 0.75) / 2
IQL_TRIALS: Outcome = {
    (0, "r1"): results(0.0),
    (0, "r2"): results(0.0),
    (1, "r1"): JobStatus.FAILED,
    (1, "r2"): results(0.75),
    (2, "r1"): results(0.125),
    (2, "r2"): results(0.125),
}
CRR_SEEDS = [0.75, 0.8125, 0.875]
BC_SEEDS = [0.5, 0.5625, 0.625]
IQL_SEEDS = [0.0, 0.75, 0.125]
#: results() makes the return 100 + 400 * success, so a seed's return follows
RETURNS = {
    name: [100.0 + 400.0 * v for v in values]
    for name, values in {"CRR": CRR_SEEDS, "BC": BC_SEEDS, "IQL": IQL_SEEDS}.items()
}
# by hand: CRR mean 2.4375 / 3 = 0.8125, deviations -0.0625, 0, 0.0625, sum of squares
# 0.0078125, / (3 - 1), sqrt -> 0.0625; BC likewise 0.5625 ± 0.0625; IQL mean
# 0.875 / 3, deviations -0.29167, 0.45833, -0.16667
IQL_MEAN = 0.875 / 3
IQL_STD = math.sqrt(((0 - IQL_MEAN) ** 2 + (0.75 - IQL_MEAN) ** 2 + (0.125 - IQL_MEAN) ** 2) / 2)
#: Welch's p of CRR against each: BC is close but tight (p < 0.01), IQL far but wide
#: (p > 0.05): against all others no star, against the second best two
P_VS_BC = float(stats.ttest_ind(CRR_SEEDS, BC_SEEDS, equal_var=False).pvalue)
P_VS_IQL = float(stats.ttest_ind(CRR_SEEDS, IQL_SEEDS, equal_var=False).pvalue)


def get(cluster: Cluster, user: UserHandle, path: str, **params: Any) -> Response:
    return cluster.client.get(path, params=params, headers=user.headers)


def get_json(cluster: Cluster, user: UserHandle, path: str, **params: Any) -> Any:
    response = get(cluster, user, path, **params)
    assert response.status_code == 200, response.text
    return response.json()


def rows_by_algorithm(board: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {row["algorithm"]: row for row in board["rows"]}


def campaign(
    cluster: Cluster,
    owner: UserHandle,
    name: str,
    workers: dict[str, Worker],
    outcome: Outcome,
    **body: Any,
) -> dict[str, Any]:
    """A campaign whose trials (``outcome``'s keys) all ran to their outcome."""
    n_seeds = 1 + max(seed for seed, _ in outcome)
    robots = sorted({robot for _, robot in outcome})
    created = create_ok(cluster, owner, name, n_seeds=n_seeds, robots=robots, **body)
    assert set(trial_jobs(created)) == set(outcome)
    finished = run_campaign(cluster, owner, name, workers, outcome)
    assert finished["state"] == "finished", finished["progress"]
    return finished


def paper_board(cluster: Cluster) -> UserHandle:
    """CRR, BC and IQL on push / real-expert, each of another user; returns a fourth
    researcher, who reads the board."""
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    for owner, algorithm, trials in (
        ("alice", "CRR", CRR_TRIALS),
        ("bob", "BC", BC_TRIALS),
        ("carol", "IQL", IQL_TRIALS),
    ):
        user = cluster.user(owner)
        campaign(cluster, user, f"{algorithm.lower()}-push", workers, trials, algorithm=algorithm)
    return cluster.user("dave")


def set_reference(cluster: Cluster, user: UserHandle, dataset: str, **values: float) -> Response:
    return cluster.client.put(
        f"{API}/datasets/push/{dataset}/reference",
        json={**values, "note": "the dataset's paper, table 1"},
        headers=user.headers,
    )


# -- one board ----------------------------------------------------------------------------


def test_the_board_by_hand(cluster: Cluster) -> None:
    dave = paper_board(cluster)
    board = get_json(cluster, dave, BOARD)
    assert (board["task"], board["dataset"], board["robot_set"]) == (
        "push",
        "real-expert",
        "standard",
    )
    assert (board["metric"], board["comparison"], board["ddof"]) == ("success", "all-others", 1)
    assert board["robots"] == ["r1", "r2"]
    assert board["data"] is None and board["data_source"] is None
    assert [row["algorithm"] for row in board["rows"]] == ["CRR", "BC", "IQL"]  # ranked
    rows = rows_by_algorithm(board)
    assert [rows[a]["campaign"] for a in ("CRR", "BC", "IQL")] == [
        "crr-push",
        "bc-push",
        "iql-push",
    ]

    for name, values in (("CRR", CRR_SEEDS), ("BC", BC_SEEDS), ("IQL", IQL_SEEDS)):
        cell = rows[name]["cell"]
        assert cell["values"] == pytest.approx(values, abs=1e-12)
        assert cell["mean"] == pytest.approx(np.mean(values), abs=1e-12)
        assert cell["std"] == pytest.approx(np.std(values, ddof=1), abs=1e-12)
        assert rows[name]["n_seeds"] == 3
        assert rows[name]["normalised"] is None
    assert rows["CRR"]["cell"]["mean"] == pytest.approx(0.8125, abs=1e-12)
    assert rows["CRR"]["cell"]["std"] == pytest.approx(0.0625, abs=1e-12)
    assert rows["BC"]["cell"]["mean"] == pytest.approx(0.5625, abs=1e-12)
    assert rows["IQL"]["cell"]["mean"] == pytest.approx(IQL_MEAN, abs=1e-12)
    assert rows["IQL"]["cell"]["std"] == pytest.approx(IQL_STD, abs=1e-12)
    # a failed trial is counted beside the values, not as a zero
    assert [
        (rows[a]["n_counted"], rows[a]["n_failed"], rows[a]["n_missing"])
        for a in ("CRR", "BC", "IQL")
    ] == [(6, 0, 0), (6, 0, 0), (5, 1, 0)]

    # bold and stars: against all others (push's default) the largest p is IQL's
    assert P_VS_BC < 0.01 and P_VS_IQL > 0.05
    assert [rows[a]["cell"]["bold"] for a in ("CRR", "BC", "IQL")] == [True, False, False]
    best = rows["CRR"]["cell"]
    assert best["p_value"] == pytest.approx(max(P_VS_BC, P_VS_IQL), rel=1e-9)
    assert best["stars"] == 0
    assert all(rows[a]["cell"]["p_value"] is None for a in ("BC", "IQL"))
    assert all(rows[a]["cell"]["stars"] == 0 for a in ("BC", "IQL"))
    # against the second best (the Lift tables' rule) only BC counts
    second = get_json(cluster, dave, BOARD, comparison="second-best")
    assert second["comparison"] == "second-best"
    best = rows_by_algorithm(second)["CRR"]["cell"]
    assert best["p_value"] == pytest.approx(P_VS_BC, rel=1e-9)
    assert best["stars"] == 2 and best["bold"]
    assert get(cluster, dave, BOARD, comparison="everyone").status_code == 422
    # ddof=0: the population std
    population = rows_by_algorithm(get_json(cluster, dave, BOARD, ddof=0))
    assert population["CRR"]["cell"]["std"] == pytest.approx(np.std(CRR_SEEDS), abs=1e-12)
    assert get(cluster, dave, BOARD, ddof=2).status_code == 422

    # the return: each seed's episode mean of it
    returns = get_json(cluster, dave, BOARD, metric="return")
    assert returns["metric"] == "return"
    by_return = rows_by_algorithm(returns)
    for name, values in RETURNS.items():
        assert by_return[name]["cell"]["values"] == pytest.approx(values, abs=1e-9)
        assert by_return[name]["cell"]["std"] == pytest.approx(np.std(values, ddof=1), abs=1e-9)
    assert by_return["CRR"]["cell"]["values"] == pytest.approx([400.0, 425.0, 450.0])
    assert by_return["CRR"]["cell"]["bold"] and not by_return["BC"]["cell"]["bold"]

    # the per-robot view: each robot's trials alone, a failed trial left out
    per_robot = {
        "r1": {"CRR": [1.0, 0.875, 0.875], "BC": [0.5, 0.625, 0.75], "IQL": [0.0, 0.125]},
        "r2": {"CRR": [0.5, 0.625, 0.875], "BC": [0.5, 0.5, 0.5], "IQL": [0.0, 0.75, 0.125]},
    }
    for robot, expected in per_robot.items():
        for name, values in expected.items():
            cell = rows[name]["per_robot"][robot]
            assert cell["values"] == pytest.approx(values, abs=1e-12), (robot, name)
            assert cell["mean"] == pytest.approx(np.mean(values), abs=1e-12)
            assert cell["std"] == pytest.approx(np.std(values, ddof=1), abs=1e-12)
            assert cell["bold"] is (name == "CRR")
    r1_best = rows["CRR"]["per_robot"]["r1"]
    r1_p = max(
        stats.ttest_ind(per_robot["r1"]["CRR"], per_robot["r1"][other], equal_var=False).pvalue
        for other in ("BC", "IQL")
    )
    assert r1_best["p_value"] == pytest.approx(float(r1_p), rel=1e-9)

    # momentary success: CRR's curves pooled bin by bin, weighted by episodes, each bin
    # over the curves that reach it (8 + 8 + 6 + 2 episodes, then 8 + 6 + 2)
    assert board["curve_bin_s"] == pytest.approx(10 * 0.02)
    assert rows["CRR"]["momentary_success"] == pytest.approx(
        [
            (0 * 8 + 0 * 8 + 0.5 * 6 + 1 * 2) / 24,
            (0.5 * 8 + 0.25 * 8 + 0.5 * 6 + 1 * 2) / 24,
            (1.0 * 8 + 0.5 * 6 + 1.0 * 2) / 16,
        ],
        abs=1e-12,
    )
    assert rows["BC"]["momentary_success"] == []


def test_the_dataset_reference_fills_data_and_normalised(cluster: Cluster) -> None:
    dave = paper_board(cluster)
    olga = cluster.user("olga", Role.OPERATOR)
    reference = f"{API}/datasets/push/real-expert/reference"
    assert get(cluster, dave, reference).status_code == 404
    assert set_reference(cluster, dave, "real-expert", success=0.9).status_code == 403
    assert set_reference(cluster, olga, "real-expert").status_code == 422  # no value
    assert set_reference(cluster, olga, "real-expert", success=1.5).status_code == 422
    stored = set_reference(cluster, olga, "real-expert", success=0.9, **{"return": 500.0})
    assert stored.status_code == 200, stored.text
    assert stored.json()["values"] == {"success": 0.9, "return": 500.0}
    assert stored.json()["source"] == "operator: olga"
    read = get_json(cluster, dave, reference)
    assert (read["values"], read["note"]) == (
        {"success": 0.9, "return": 500.0},
        "the dataset's paper, table 1",
    )

    board = get_json(cluster, dave, BOARD)
    assert board["data"] == 0.9 and board["data_source"] == "operator: olga"
    rows = rows_by_algorithm(board)
    assert rows["CRR"]["normalised"] == pytest.approx(0.8125 / 0.9, abs=1e-12)
    assert rows["IQL"]["normalised"] == pytest.approx(IQL_MEAN / 0.9, abs=1e-12)
    returns = rows_by_algorithm(get_json(cluster, dave, BOARD, metric="return"))
    assert returns["BC"]["normalised"] == pytest.approx(np.mean(RETURNS["BC"]) / 500.0)

    # an operator's second entry replaces the first
    set_reference(cluster, olga, "real-expert", success=0.8)
    board = get_json(cluster, dave, BOARD)
    assert board["data"] == 0.8
    assert get_json(cluster, dave, BOARD, metric="return")["data"] is None


def test_exports_and_plots(cluster: Cluster) -> None:
    dave = paper_board(cluster)
    olga = cluster.user("olga", Role.OPERATOR)
    set_reference(cluster, olga, "real-expert", success=0.9)

    as_csv = get(cluster, dave, BOARD, format="csv", comparison="second-best")
    assert as_csv.status_code == 200, as_csv.text
    assert as_csv.headers["content-type"] == "text/csv; charset=utf-8"
    assert (
        'filename="push-real-expert-standard-success.csv"' in as_csv.headers["content-disposition"]
    )
    comment, *lines = as_csv.text.splitlines()
    assert comment.startswith("# mean ± std over seeds (ddof=1)")
    assert "against the second best" in comment
    table = list(csv.DictReader(io.StringIO("\n".join(lines))))
    assert [row["algorithm"] for row in table] == ["CRR", "BC", "IQL"]
    crr = table[0]
    assert float(crr["mean"]) == pytest.approx(0.8125, abs=1e-12)
    assert float(crr["std"]) == pytest.approx(0.0625, abs=1e-12)
    assert (crr["bold"], crr["stars"], crr["n_seeds"]) == ("true", "2", "3")
    assert float(crr["p_value"]) == pytest.approx(P_VS_BC, rel=1e-9)
    assert [float(v) for v in crr["values"].split(";")] == pytest.approx(CRR_SEEDS)
    assert float(crr["data"]) == 0.9 and crr["data_source"] == "operator: olga"
    assert float(crr["normalised"]) == pytest.approx(0.8125 / 0.9, abs=1e-12)
    assert (table[2]["n_counted"], table[2]["n_failed"], table[2]["n_missing"]) == ("5", "1", "0")
    assert (table[1]["bold"], table[1]["stars"], table[1]["p_value"]) == ("false", "0", "")

    markdown = get(cluster, dave, BOARD, format="markdown", comparison="second-best")
    assert markdown.headers["content-type"] == "text/markdown; charset=utf-8"
    lines = markdown.text.splitlines()
    assert lines[0].startswith("| Algorithm | Success rate | Normalised |")
    assert lines[2].startswith("| data | 0.90 |")
    assert lines[3] == "| CRR | **0.81 ± 0.06** \\*\\* | 0.90 | 3 | 6 | 0 | 0 |"
    assert lines[4] == "| BC | 0.56 ± 0.06 | 0.62 | 3 | 6 | 0 | 0 |"
    assert (
        lines[5]
        == f"| IQL | {IQL_MEAN:.2f} ± {IQL_STD:.2f} | {IQL_MEAN / 0.9:.2f} | 3 | 5 | 1 | 0 |"
    )
    # the default (all others): CRR is bold without a star
    plain = get(cluster, dave, BOARD, format="markdown").text.splitlines()
    assert plain[3].startswith("| CRR | **0.81 ± 0.06** | ")

    latex = get(cluster, dave, BOARD, format="latex", comparison="second-best")
    assert latex.headers["content-type"] == "application/x-latex; charset=utf-8"
    text = latex.text
    assert "\\toprule" in text and "\\bottomrule" in text and "\\begin{tabular}" in text
    assert (
        "CRR & \\( \\mathbf{0.81 \\pm 0.06} \\)$^{**}$ & \\( 0.90 \\) & 3 & 6 & 0 & 0 \\\\" in text
    )
    assert "BC & \\( 0.56 \\pm 0.06 \\) & " in text
    assert "ddof=1" in text.splitlines()[0]
    returns = get(cluster, dave, BOARD, format="latex", metric="return").text
    assert "\\( \\mathbf{425 \\pm 25} \\)" in returns  # returns with no decimals
    assert get(cluster, dave, BOARD, format="pdf").status_code == 422

    for plot in ("momentary-success", "success-per-robot"):
        png = get(cluster, dave, f"{BOARD}/plots/{plot}.png")
        assert png.status_code == 200, (plot, png.text)
        assert png.headers["content-type"] == "image/png"
        assert png.content.startswith(PNG_SIGNATURE)
    normalised = get(cluster, dave, f"{API}/leaderboards/push/plots/normalised.png")
    assert normalised.status_code == 200 and normalised.content.startswith(PNG_SIGNATURE)
    assert get(cluster, dave, f"{BOARD}/plots/speed.png").status_code == 422
    # an empty board still draws (a "no data" plot), and unauthenticated is refused
    empty = get(cluster, dave, f"{API}/leaderboards/lift/nothing/plots/momentary-success.png")
    assert empty.status_code == 200 and empty.content.startswith(PNG_SIGNATURE)
    assert cluster.client.get(BOARD).status_code == 401
    assert cluster.client.get(f"{BOARD}/plots/momentary-success.png").status_code == 401


# -- what is a row ------------------------------------------------------------------------


def test_failed_and_missing_trials_are_counted_beside_the_values(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(evaluation_robot_wait_s=WAIT_S)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    created = create_ok(cluster, alice, "crr-push", n_seeds=3)
    operator_robot_action(cluster, olga, "r2", "drain")
    jobs = trial_jobs(created)
    # seed 2's only trial that runs crashes: that seed has no value at all
    outcome: Outcome = {
        (0, "r1"): results(0.5),
        (1, "r1"): results(0.25),
        (2, "r1"): JobStatus.FAILED,
    }
    run_campaign(cluster, alice, "crr-push", workers, outcome)
    for seed in range(3):
        age_wait(cluster, jobs[(seed, "r2")], 2 * WAIT_S)
    assert cluster.dispatch() == []
    finished = get_campaign(cluster, alice, "crr-push")
    assert finished["state"] == "finished"
    assert (finished["progress"]["missing"], finished["progress"]["failed"]) == (3, 1)

    (row,) = get_json(cluster, alice, BOARD)["rows"]
    assert row["cell"]["values"] == [0.5, 0.25]
    assert row["cell"]["mean"] == pytest.approx(0.375)
    assert row["cell"]["std"] == pytest.approx(np.std([0.5, 0.25], ddof=1))
    # the campaign's three seeds, two of them with a value
    assert (row["n_seeds"], row["n_counted"], row["n_failed"], row["n_missing"]) == (3, 2, 1, 3)
    assert row["per_robot"]["r2"]["values"] == [] and row["per_robot"]["r2"]["mean"] is None
    assert row["per_robot"]["r1"]["values"] == [0.5, 0.25]
    markdown = get(cluster, alice, BOARD, format="markdown").text.splitlines()
    assert markdown[3] == "| CRR | **0.38 ± 0.18** | – | 2/3 | 2 | 1 | 3 |"
    # one algorithm: bold, nothing to test against
    assert row["cell"]["bold"] and row["cell"]["p_value"] is None and row["cell"]["stars"] == 0


def test_the_csv_counts_a_campaigns_seeds_beside_the_seeds_with_values(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    workers = {"r1": cluster.robot("r1")}
    campaign(
        cluster,
        alice,
        "crr-push",
        workers,
        {(0, "r1"): results(0.5), (1, "r1"): results(0.75), (2, "r1"): JobStatus.FAILED},
    )
    text = get(cluster, alice, BOARD, format="csv").text
    (row,) = csv.DictReader(io.StringIO("\n".join(text.splitlines()[1:])))
    assert row["n_seeds"] == "2"  # the mean's n
    assert row["campaign_seeds"] == "3"  # the campaign's seeds


def test_the_newest_campaign_not_cancelled_is_the_row(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    workers = {"r1": cluster.robot("r1")}
    campaign(cluster, alice, "crr-v1", workers, {(0, "r1"): results(0.5), (1, "r1"): results(0.7)})
    campaign(
        cluster,
        bob,
        "bc-v1",
        workers,
        {(0, "r1"): results(0.2), (1, "r1"): results(0.4)},
        algorithm="BC",
    )
    # a newer CRR campaign replaces the row, even before it has results
    create_ok(cluster, alice, "crr-v2", n_seeds=2, robots=["r1"])
    rows = rows_by_algorithm(get_json(cluster, bob, BOARD))
    assert rows["CRR"]["campaign"] == "crr-v2"
    assert rows["CRR"]["cell"]["mean"] is None and rows["CRR"]["n_seeds"] == 2
    assert [row["algorithm"] for row in get_json(cluster, bob, BOARD)["rows"]] == ["BC", "CRR"]
    assert rows["BC"]["cell"]["bold"] and rows["BC"]["cell"]["p_value"] is None
    # cancelled, it steps aside for the older one
    assert action(cluster, alice, "crr-v2", "cancel").status_code == 200
    rows = rows_by_algorithm(get_json(cluster, bob, BOARD))
    assert rows["CRR"]["campaign"] == "crr-v1"
    assert rows["CRR"]["cell"]["values"] == pytest.approx([0.5, 0.7])
    # the only campaign of an algorithm cancelled: its row is gone
    assert action(cluster, bob, "bc-v1", "cancel").status_code == 200
    assert [row["algorithm"] for row in get_json(cluster, alice, BOARD)["rows"]] == ["CRR"]
    index = get_json(cluster, alice, f"{API}/leaderboards")
    assert index == [
        {"task": "push", "dataset": "real-expert", "robot_set": "standard", "algorithms": ["CRR"]}
    ]
    # resumed, it is back
    assert action(cluster, bob, "bc-v1", "resume").status_code == 200
    assert {row["algorithm"] for row in get_json(cluster, alice, BOARD)["rows"]} == {"BC", "CRR"}


def test_holdout_boards_the_task_table_and_the_index(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    olga = cluster.user("olga", Role.OPERATOR)
    workers = {name: cluster.robot(name) for name in ("r1", "r2", "r3")}
    assert define_robot_set(cluster, olga, "holdout", ["r3"]).status_code == 200
    expert = {(0, "r1"): results(0.8), (1, "r1"): results(0.9)}
    campaign(cluster, alice, "crr-expert", workers, expert)
    campaign(
        cluster,
        bob,
        "bc-expert",
        workers,
        {(0, "r1"): results(0.6), (1, "r1"): results(0.4)},
        algorithm="BC",
    )
    campaign(
        cluster,
        alice,
        "crr-mixed",
        workers,
        {(0, "r2"): results(0.3), (1, "r2"): results(0.5)},
        dataset="real-mixed",
    )
    created = create_ok(cluster, alice, "crr-holdout", n_seeds=2, robot_set="holdout")
    assert created["robots"] == ["r3"]
    run_campaign(
        cluster, alice, "crr-holdout", workers, {(0, "r3"): results(0.25), (1, "r3"): results(0.35)}
    )
    set_reference(cluster, olga, "real-expert", success=0.8)
    set_reference(cluster, olga, "real-mixed", success=0.5)

    # the hold-out results are a board of their own, and stay off the standard one
    standard = rows_by_algorithm(get_json(cluster, bob, BOARD))
    assert standard["CRR"]["campaign"] == "crr-expert"
    assert standard["CRR"]["cell"]["values"] == pytest.approx([0.8, 0.9])
    holdout = get_json(cluster, bob, BOARD, robot_set="holdout")
    assert holdout["robot_set"] == "holdout" and holdout["robots"] == ["r3"]
    ((row),) = holdout["rows"]
    assert (row["algorithm"], row["campaign"]) == ("CRR", "crr-holdout")
    assert row["cell"]["values"] == pytest.approx([0.25, 0.35])
    assert holdout["data"] == 0.8  # the dataset's value, whatever the robots
    assert get(cluster, bob, BOARD, robot_set="no such").status_code == 422
    assert get_json(cluster, bob, BOARD, robot_set="nothing-here")["rows"] == []

    # the task table: rows are datasets, normalised averaged over the datasets with both
    table = get_json(cluster, bob, f"{API}/leaderboards/push")
    assert table["algorithms"] == ["BC", "CRR"] and table["comparison"] == "all-others"
    assert [r["dataset"] for r in table["rows"]] == ["real-expert", "real-mixed"]
    expert_row, mixed_row = table["rows"]
    assert (expert_row["data"], mixed_row["data"]) == (0.8, 0.5)
    assert expert_row["cells"]["CRR"]["mean"] == pytest.approx(0.85)
    assert expert_row["cells"]["CRR"]["bold"] and not expert_row["cells"]["BC"]["bold"]
    p_expert = stats.ttest_ind([0.8, 0.9], [0.6, 0.4], equal_var=False).pvalue
    assert expert_row["cells"]["CRR"]["p_value"] == pytest.approx(float(p_expert), rel=1e-9)
    assert mixed_row["cells"]["BC"] is None
    assert mixed_row["cells"]["CRR"]["mean"] == pytest.approx(0.4)
    assert mixed_row["cells"]["CRR"]["bold"]
    assert table["normalised"]["CRR"] == pytest.approx((0.85 / 0.8 + 0.4 / 0.5) / 2)
    assert table["normalised"]["BC"] == pytest.approx(0.5 / 0.8)
    assert table["normalised_over"] == {"BC": 1, "CRR": 2}
    held = get_json(cluster, bob, f"{API}/leaderboards/push", robot_set="holdout")
    assert held["algorithms"] == ["CRR"] and [r["dataset"] for r in held["rows"]] == ["real-expert"]

    markdown = get(cluster, bob, f"{API}/leaderboards/push", format="markdown")
    assert markdown.headers["content-type"] == "text/markdown; charset=utf-8"
    lines = markdown.text.splitlines()
    assert lines[0] == "| Dataset | data | BC | CRR |"
    assert lines[2] == "| real-expert | 0.80 | 0.50 ± 0.14 | **0.85 ± 0.07** |"
    assert lines[3] == "| real-mixed | 0.50 | – | **0.40 ± 0.14** |"
    assert lines[4] == f"| normalised |  | {0.5 / 0.8:.2f} (1/2) | {(0.85 / 0.8 + 0.8) / 2:.2f} |"
    table_csv = get(cluster, bob, f"{API}/leaderboards/push", format="csv")
    assert table_csv.headers["content-type"] == "text/csv; charset=utf-8"
    parsed = list(csv.DictReader(io.StringIO("\n".join(table_csv.text.splitlines()[1:]))))
    assert [(r["dataset"], r["BC:mean"]) for r in parsed] == [
        ("real-expert", "0.5"),
        ("real-mixed", ""),
    ]
    latex = get(cluster, bob, f"{API}/leaderboards/push", format="latex").text
    assert (
        "real-expert & \\( 0.80 \\) & \\( 0.50 \\pm 0.14 \\) & \\( \\mathbf{0.85 \\pm 0.07} \\)"
        in latex
    )

    index = get_json(cluster, bob, f"{API}/leaderboards")
    assert index == [
        {"task": "push", "dataset": "real-expert", "robot_set": "holdout", "algorithms": ["CRR"]},
        {
            "task": "push",
            "dataset": "real-expert",
            "robot_set": "standard",
            "algorithms": ["BC", "CRR"],
        },
        {"task": "push", "dataset": "real-mixed", "robot_set": "standard", "algorithms": ["CRR"]},
    ]
    # lift's boards compare with the second best by default, as the paper's Lift tables
    lift = get_json(cluster, bob, f"{API}/leaderboards/lift/real-expert")
    assert (lift["comparison"], lift["rows"]) == ("second-best", [])
    assert get_json(cluster, bob, f"{API}/leaderboards/lift")["comparison"] == "second-best"
    assert get(cluster, bob, f"{API}/leaderboards/stack/real-expert").status_code == 422


def test_two_owners_of_one_algorithm_label_are_two_rows(cluster: Cluster) -> None:
    """Nobody's campaign replaces another researcher's row: the label gets the owner."""
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    workers = {"r1": cluster.robot("r1")}
    campaign(cluster, alice, "crr-a", workers, {(0, "r1"): results(0.5), (1, "r1"): results(0.7)})
    rows = rows_by_algorithm(get_json(cluster, bob, BOARD))
    assert list(rows) == ["CRR"]
    campaign(cluster, bob, "crr-b", workers, {(0, "r1"): results(0.1), (1, "r1"): results(0.3)})
    rows = rows_by_algorithm(get_json(cluster, bob, BOARD))
    assert list(rows) == ["CRR (alice)", "CRR (bob)"]
    assert rows["CRR (alice)"]["campaign"] == "crr-a" and rows["CRR (alice)"]["cell"]["bold"]
    assert rows["CRR (bob)"]["cell"]["values"] == pytest.approx([0.1, 0.3])
    table = get_json(cluster, bob, f"{API}/leaderboards/push")
    assert table["algorithms"] == ["CRR (alice)", "CRR (bob)"]
