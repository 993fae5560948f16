"""The dashboard's leaderboard page in a real browser (Debian's chromium driven by
Playwright, against uvicorn on a free port), ``browser_harness``.

Two researchers' campaigns run to the end on two fake robots (the internal API with each
robot's token, as a worker reports), with per-trial results chosen so that the stars are
known by hand; a third researcher, who owns none of them, reads the page. What the page
shows is compared with the API's answer, formatted as the exports format it.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

import server_fixtures as sf
from browser_harness import (  # noqa: F401 (the fixtures browser, live)
    API,
    TIMEOUT_MS,
    Live,
    browser,
    check_not_blank,
    keep_screenshot,
    live,
)
from playwright.sync_api import Browser, Page, expect
from scipy import stats

from trifinger_cluster.policy_interface.protocol.benchmark_api import Comparison, LeaderboardRow
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.leaderboard_export import (
    METRIC_DECIMALS,
    NORMALISED_DECIMALS,
    format_number,
    method_note,
)
from trifinger_cluster.server.models import Role

ROBOTS = ("sim-1", "sim-2")
EPISODES = 8
CURVE_BINS = 12
#: (success, return) of each trial: seed by seed, robot by robot (ROBOTS' order)
Trials = list[list[tuple[float, float]]]
# real-expert: CRR's seeds succeed 0.8125, 0.875, 0.875, BC's 0.4375, 0.3125, 0.5
# (Welch p = 0.0085: CRR has **); BC's returns -100, -105, -98 beat CRR's -120, -110,
# -115 (p = 0.020: BC has * there)
EXPERT_CRR: Trials = [
    [(0.875, -125.0), (0.75, -115.0)],
    [(1.0, -105.0), (0.75, -115.0)],
    [(0.875, -110.0), (0.875, -120.0)],
]
EXPERT_BC: Trials = [
    [(0.5, -95.0), (0.375, -105.0)],
    [(0.375, -100.0), (0.25, -110.0)],
    [(0.5, -98.0), (0.5, -98.0)],
]
# real-mixed: BC 0.75, 0.875 beats CRR 0.5, 0.625 but not significantly (p = 0.106);
# one of BC's trials fails (its seed's value is its other trial's)
MIXED_CRR: Trials = [[(0.5, -150.0), (0.5, -150.0)], [(0.625, -140.0), (0.625, -140.0)]]
MIXED_BC: Trials = [[(0.75, -130.0), (0.75, -130.0)], [(0.875, -120.0), (0.875, -120.0)]]
# the hold-out robot (sim-2 alone): one algorithm, so bold and no test
HOLD_OUT = "hold-out"
HOLD_OUT_CRR: Trials = [[(0.625, -130.0)], [(0.75, -125.0)]]
REFERENCES = {"real-expert": (0.6, -130.0), "real-mixed": (0.5, -150.0)}


def _seed_values(trials: Trials, metric: int) -> list[float]:
    return [statistics.mean(trial[metric] for trial in seed) for seed in trials]


def _summary(success: float, return_: float) -> dict[str, Any]:
    curve = [round(success * min(1.0, i / (CURVE_BINS / 2)), 4) for i in range(CURVE_BINS)]
    return {
        "success": {"mean": success, "std": 0.0},
        "return": {"mean": return_, "std": 0.0},
        "n_episodes": EPISODES,
        "curve_bin_steps": 10,
        "momentary_success_curve": curve,
    }


def test_the_page_is_served_under_the_dashboard_policy(live: Live) -> None:  # noqa: F811
    """Its CSP allows no inline script or style: the page builds its DOM from text."""
    page = live.http.get("/dashboard/leaderboard")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert "/dashboard/static/leaderboard.js" in page.text
    assert "<script>" not in page.text and "style=" not in page.text
    script = live.http.get("/dashboard/static/leaderboard.js")
    assert script.headers["content-type"].startswith("text/javascript")
    for unsafe in ("innerHTML", "insertAdjacentHTML", "eval(", "document.write"):
        assert unsafe not in script.text, unsafe


def _run_campaign(
    server: Live,
    owner: str,
    robots: dict[str, str],
    name: str,
    dataset: str,
    algorithm: str,
    trials: Trials,
    robot_set: str | None = None,
    failing: tuple[int, str] | None = None,
) -> None:
    """Create the campaign (on ROBOTS, or on a named robot set) and report each of its
    trials to the end with its results, as the robots' workers would; the ``failing``
    (seed, robot) trial's policy fails instead."""
    on: dict[str, Any] = {"robots": list(ROBOTS)} if robot_set is None else {"robot_set": robot_set}
    created = server.post(
        f"{API}/campaigns",
        owner,
        json={
            "name": name,
            "task": "push",
            "dataset": dataset,
            "algorithm": algorithm,
            "seeds": [
                {"repository": sf.REPOSITORY, "ref": f"seed-{i}"} for i in range(len(trials))
            ],
            **on,
            "clock": "fast",
            "episode_length": 10,
        },
    )
    assert created.status_code == 202, created.text
    campaign_robots = created.json()["robots"]
    of_job = {t["job_id"]: (t["seed"], t["robot"]) for t in created.json()["trials"]}
    assert len(of_job) == len(trials) * len(campaign_robots)
    dispatcher = Dispatcher(server.db, server.settings, server.sent.append)
    done: set[int] = set()
    for _ in range(len(of_job) + 2):  # a round per trial at most: two robots, one job each
        for assignment in dispatcher.run_once():
            seed, robot = of_job[assignment.job_id]
            assert robot == assignment.robot_name  # a trial runs on its own robot
            token, job = robots[robot], assignment.job_id
            server.internal(token, f"/jobs/{job}/claim")
            server.internal(token, f"/jobs/{job}/state", json={"state": "running"})
            if (seed, robot) == failing:
                failed = {"state": "failed", "message": "the policy raised"}
                server.internal(token, f"/jobs/{job}/state", json=failed)
                done.add(job)
                continue
            server.internal(token, f"/jobs/{job}/state", json={"state": "self_test"})
            results = _summary(*trials[seed][campaign_robots.index(robot)])
            server.internal(
                token, f"/jobs/{job}/state", json={"state": "succeeded", "results": results}
            )
            done.add(job)
        if done == set(of_job):
            break
    assert done == set(of_job)
    status = server.get(f"{API}/campaigns/{name}", owner).json()
    assert status["state"] == "finished", status


def _api(server: Live, token: str, path: str, **params: str) -> Any:
    response = server.get(f"{API}{path}", token, params=params)
    assert response.status_code == 200, response.text
    return response.json()


def _cell_text(cell: dict[str, Any], decimals: int) -> str:
    """As the exports write it: no ± without a std (one seed, ddof=1)."""
    text = format_number(cell["mean"], decimals)
    return text if cell["std"] is None else f"{text} ± {format_number(cell['std'], decimals)}"


def _check_cell(page: Page, selector: str, cell: dict[str, Any] | None, decimals: int) -> None:
    """The page's cell is the API's: its numbers, bold and stars, the p-value behind it."""
    td = page.locator(selector)
    if cell is None or cell["mean"] is None:
        expect(td).to_have_text("–")
        return
    expect(td.locator(".value")).to_have_text(_cell_text(cell, decimals))
    assert float(td.get_attribute("data-mean") or "nan") == cell["mean"]
    std = td.get_attribute("data-std")
    assert std == "" if cell["std"] is None else float(std or "nan") == cell["std"]
    expect(td.locator("strong")).to_have_count(1 if cell["bold"] else 0)
    if cell["stars"]:
        expect(td.locator(".stars")).to_have_text("*" * cell["stars"])
    else:
        expect(td.locator(".stars")).to_have_count(0)
    if cell["p_value"] is None:
        assert td.get_attribute("data-p-value") == ""
    else:
        assert float(td.get_attribute("data-p-value") or "nan") == cell["p_value"]
        assert "Welch's t-test against" in (td.get_attribute("title") or "")
        assert "p = " in (td.get_attribute("title") or "")


def _check_board(page: Page, board: dict[str, Any]) -> None:
    decimals = METRIC_DECIMALS[board["metric"]]
    rows = page.locator("#board tbody tr[data-algorithm]")
    expect(rows).to_have_count(len(board["rows"]))
    expect(page.locator("#board-data td").nth(2)).to_have_text(
        format_number(board["data"], decimals)
    )
    for rank, row in enumerate(board["rows"], start=1):
        tr = f'#board tbody tr[data-algorithm="{row["algorithm"]}"]'
        expect(page.locator(tr)).to_have_attribute("data-rank", str(rank))
        _check_cell(page, f'{tr} td[data-column="metric"]', row["cell"], decimals)
        expected = {
            "normalised": format_number(row["normalised"], NORMALISED_DECIMALS),
            "seeds": LeaderboardRow.model_validate(row).seeds_text,
            "counted": str(row["n_counted"]),
            "failed": str(row["n_failed"]),
            "missing": str(row["n_missing"]),
            "campaign": row["campaign"],
        }
        for column, text in expected.items():
            expect(page.locator(f'{tr} td[data-column="{column}"]')).to_have_text(text)
        for robot in board["robots"]:
            per_robot = f'#per-robot tbody tr[data-algorithm="{row["algorithm"]}"]'
            _check_cell(
                page, f'{per_robot} td[data-robot="{robot}"]', row["per_robot"].get(robot), decimals
            )
    expect(page.locator("#board-method")).to_have_text(
        method_note(board["ddof"], Comparison(board["comparison"]))
    )


def _check_task_table(page: Page, table: dict[str, Any]) -> None:
    decimals = METRIC_DECIMALS[table["metric"]]
    expect(page.locator("#task-table tbody tr[data-dataset]")).to_have_count(len(table["rows"]))
    header = page.locator("#task-table thead th")
    expect(header).to_have_text(["Dataset", "data", *table["algorithms"]])
    for row in table["rows"]:
        tr = f'#task-table tbody tr[data-dataset="{row["dataset"]}"]'
        expect(page.locator(f'{tr} td[data-column="data"]')).to_have_text(
            format_number(row["data"], decimals)
        )
        for algorithm in table["algorithms"]:
            cell = row["cells"][algorithm]
            _check_cell(page, f'{tr} td[data-algorithm="{algorithm}"]', cell, decimals)
    for algorithm in table["algorithms"]:
        td = page.locator(f'#task-normalised td[data-algorithm="{algorithm}"]')
        expect(td).to_have_text(format_number(table["normalised"][algorithm], NORMALISED_DECIMALS))
    assert (
        page.locator("#task-method")
        .inner_text()
        .startswith(method_note(table["ddof"], Comparison(table["comparison"])))
    )


def test_leaderboard_page_for_a_researcher(live: Live, browser: Browser, tmp_path: Path) -> None:  # noqa: F811
    operator = live.user("olga", Role.OPERATOR)
    alice, bob, carol = live.user("alice"), live.user("bob"), live.user("carol")
    robots = {name: live.robot(name) for name in ROBOTS}
    for token in robots.values():
        live.internal(token, "/robots/heartbeat")
    for dataset, (success, return_) in REFERENCES.items():
        response = live.http.put(
            f"{API}/datasets/push/{dataset}/reference",
            json={"success": success, "return": return_, "note": "entered for the test"},
            headers={"Authorization": f"Bearer {operator}"},
        )
        assert response.status_code == 200, response.text
    page = browser.new_page(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    page.set_default_timeout(TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    page.goto(f"{live.base}/dashboard/leaderboard")
    expect(page.locator("#login-form")).to_be_visible()
    page.fill("#token-input", carol)
    page.click("#login-button")
    expect(page.locator("#who")).to_contain_text("carol (researcher)")
    expect(page.locator("#no-boards")).to_contain_text("campaign create")  # none yet

    _run_campaign(live, alice, robots, "crr-expert", "real-expert", "CRR", EXPERT_CRR)
    _run_campaign(live, bob, robots, "bc-expert", "real-expert", "BC", EXPERT_BC)
    _run_campaign(live, alice, robots, "crr-mixed", "real-mixed", "CRR", MIXED_CRR)
    _run_campaign(live, bob, robots, "bc-mixed", "real-mixed", "BC", MIXED_BC, failing=(1, "sim-2"))
    defined = live.http.put(
        f"{API}/robot-sets/{HOLD_OUT}",
        json={"robots": ["sim-2"], "description": "not used for data collection"},
        headers={"Authorization": f"Bearer {operator}"},
    )
    assert defined.status_code == 200, defined.text
    _run_campaign(live, alice, robots, "crr-hold-out", "real-expert", "CRR", HOLD_OUT_CRR, HOLD_OUT)

    # the stars, by hand: CRR's success ** on real-expert, BC's return * there
    crr, bc = _seed_values(EXPERT_CRR, 0), _seed_values(EXPERT_BC, 0)
    assert stats.ttest_ind(crr, bc, equal_var=False).pvalue < 0.01
    board = _api(live, carol, "/leaderboards/push/real-expert")
    assert [r["algorithm"] for r in board["rows"]] == ["CRR", "BC"]
    best, other = board["rows"][0]["cell"], board["rows"][1]["cell"]
    assert (best["bold"], best["stars"], other["bold"], other["stars"]) == (True, 2, False, 0)
    assert best["mean"] == statistics.mean(crr)
    assert abs(best["std"] - statistics.stdev(crr)) < 1e-12

    # the campaigns have ended: a refresh shows their boards
    expect(page.locator("#board-section")).to_be_hidden()
    page.click("#refresh")
    expect(page.locator("#no-boards")).to_be_hidden()

    # the first board, the task's default comparison (none in the query)
    expect(page.locator("#boards-count")).to_have_text("(3 boards)")
    expect(page.locator("#task")).to_have_value("push")
    expect(page.locator("#dataset")).to_have_value("real-expert")
    expect(page.locator("#robot-set")).to_have_value("standard")
    expect(page.locator("#comparison")).to_have_value("")
    expect(page.locator("#comparison-default")).to_contain_text("all other algorithms")
    _check_board(page, board)
    expect(
        page.locator('#board tr[data-algorithm="CRR"] td[data-column="metric"]')
    ).to_contain_text("**")
    expect(page.locator("#per-robot thead th")).to_have_text(["Algorithm", *ROBOTS])
    _check_task_table(page, _api(live, carol, "/leaderboards/push"))

    # the plots: fetched with the token, shown through blob URLs, decoded
    for plot in ("momentary-success", "success-per-robot", "normalised"):
        image = page.locator(f"#plot-{plot}")
        expect(image).to_be_visible()
        assert (image.get_attribute("src") or "").startswith("blob:")
        page.wait_for_function(f"document.getElementById('plot-{plot}').naturalWidth > 0")

    # an export: the server's own text, under its own file name
    with page.expect_download() as download:
        page.locator('#board-downloads a[data-format="csv"]').click()
    expected_csv = live.get(f"{API}/leaderboards/push/real-expert", carol, params={"format": "csv"})
    assert download.value.suggested_filename == "push-real-expert-standard-success.csv"
    assert Path(download.value.path()).read_text() == expected_csv.text
    assert "CRR" in expected_csv.text and "BC" in expected_csv.text

    shot = tmp_path / "dashboard-leaderboard.png"
    page.screenshot(path=str(shot), full_page=True)
    check_not_blank(shot)
    keep_screenshot(shot)

    # the return: BC is best now, with one star
    page.select_option("#metric", "return")
    expect(page.locator("#board thead")).to_contain_text("Return (mean ± std)")
    returns = _api(live, carol, "/leaderboards/push/real-expert", metric="return")
    assert [r["algorithm"] for r in returns["rows"]] == ["BC", "CRR"]
    assert returns["rows"][0]["cell"]["stars"] == 1
    _check_board(page, returns)
    _check_task_table(page, _api(live, carol, "/leaderboards/push", metric="return"))
    assert "metric=return" in page.url

    # another dataset, and stars against the second best (a parameter of the page's URL)
    page.select_option("#dataset", "real-mixed")
    page.select_option("#metric", "success")
    page.select_option("#comparison", "second-best")
    expect(page.locator("#board-method")).to_contain_text("against the second best")
    mixed = _api(
        live, carol, "/leaderboards/push/real-mixed", comparison=Comparison.SECOND_BEST.value
    )
    assert [r["cell"]["stars"] for r in mixed["rows"]] == [0, 0]  # p = 0.106
    assert [(r["n_counted"], r["n_failed"]) for r in mixed["rows"]] == [(3, 1), (4, 0)]
    _check_board(page, mixed)
    assert "comparison=second-best" in page.url and "dataset=real-mixed" in page.url

    # the hold-out robot's board: its own robot set, its one robot
    page.select_option("#dataset", "real-expert")
    page.select_option("#robot-set", HOLD_OUT)
    expect(page.locator("#board-title")).to_contain_text(f"on robot set {HOLD_OUT}")
    hold_out = _api(
        live,
        carol,
        "/leaderboards/push/real-expert",
        robot_set=HOLD_OUT,
        comparison=Comparison.SECOND_BEST.value,
    )
    assert hold_out["robots"] == ["sim-2"] and hold_out["rows"][0]["cell"]["p_value"] is None
    _check_board(page, hold_out)
    expect(page.locator("#per-robot thead th")).to_have_text(["Algorithm", "sim-2"])
    _check_task_table(
        page,
        _api(live, carol, "/leaderboards/push", robot_set=HOLD_OUT, comparison="second-best"),
    )
    assert f"robot_set={HOLD_OUT}" in page.url
    page.select_option("#robot-set", "standard")
    page.select_option("#dataset", "real-mixed")
    _check_board(page, mixed)

    # the URL opens the same board again
    page.reload()
    expect(page.locator("#dataset")).to_have_value("real-mixed")
    expect(page.locator("#comparison")).to_have_value("second-best")
    _check_board(page, mixed)
    assert not errors, errors
