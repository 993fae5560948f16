"""Per-episode metrics, aggregate, results.json, reward plot, results table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread
from rich.table import Table

from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.tasks import LIFT, PUSH
from trifinger_cluster.worker.results import (
    CURVE_BIN_STEPS,
    METRICS,
    aggregate,
    episode_summary,
    format_results_table,
    plot_rewards,
    results_table,
    write_results,
)


def make_record(
    achieved: list[bool],
    rewards: list[float] | None = None,
    index: int = 0,
    end: EpisodeEnd = EpisodeEnd.COMPLETED,
    late_ticks: list[int] | None = None,
    latency_s: list[float] | None = None,
) -> EpisodeRecord:
    n = len(achieved)
    # numpy scalar types on purpose: the summary must turn them into plain Python values.
    rew = np.asarray(rewards if rewards is not None else np.linspace(0.1, 0.9, n), np.float32)
    late = np.asarray(late_ticks if late_ticks is not None else [0] * n, dtype=np.int32)
    lat = np.asarray(latency_s if latency_s is not None else [0.001] * n, dtype=np.float32)
    t_obs = np.arange(n, dtype=np.int64) * 20
    return EpisodeRecord(
        episode_index=np.int64(index),
        robot_id=np.int64(5),
        goal=Goal(
            position=np.array([0.01, -0.02, 0.0325], dtype=np.float32),
            orientation=np.array([0, 0, 0, 1], dtype=np.float64),
        ),
        observations=np.zeros((n, 97), dtype=np.float32),
        actions=np.zeros((n, 9)),
        rewards=rew,
        achieved=np.asarray(achieved, dtype=bool),
        t_obs=t_obs,
        t_action=t_obs + 10 + late,
        policy_latency_s=lat,
        late_ticks=late,
        end=end,
        message="" if end is EpisodeEnd.COMPLETED else "policy raised ValueError",
        duration_s=np.float64(15.0),
    )


def assert_plain(value: Any) -> None:
    """Only JSON's own Python types, recursively (no numpy scalars anywhere)."""
    if isinstance(value, dict):
        for k, v in value.items():
            assert type(k) is str
            assert_plain(v)
    elif isinstance(value, list):
        for v in value:
            assert_plain(v)
    else:
        assert value is None or type(value) in (int, float, str, bool), (value, type(value))


@pytest.mark.parametrize(
    ("achieved", "success", "transient", "momentary"),
    [
        ([False, False, True, True, True], 1, 1, 0.6),
        ([True, True, False, False, False], 0, 1, 0.4),
        ([False] * 5, 0, 0, 0.0),
        ([True] * 5, 1, 1, 1.0),
        ([False, True, False, True, True], 1, 1, 0.6),
    ],
)
def test_success_metrics(
    achieved: list[bool], success: int, transient: int, momentary: float
) -> None:
    s = episode_summary(make_record(achieved))
    assert s["success"] == success and type(s["success"]) is int
    assert s["transient_success"] == transient and type(s["transient_success"]) is int
    assert s["mean_momentary_success"] == pytest.approx(momentary)


def test_not_completed_is_never_a_success() -> None:
    s = episode_summary(make_record([True] * 5, end=EpisodeEnd.POLICY_ERROR))
    assert s["success"] == 0
    assert s["transient_success"] == 1
    assert s["mean_momentary_success"] == 1.0
    assert s["end"] == "policy_error"
    assert s["message"] == "policy raised ValueError"


def test_empty_episode() -> None:
    s = episode_summary(make_record([], end=EpisodeEnd.POLICY_DIED))
    assert (s["success"], s["transient_success"], s["mean_momentary_success"]) == (0, 0, 0.0)
    assert s["return"] == 0.0 and s["max_reward"] == 0.0 and s["n_steps"] == 0
    assert s["policy_latency_p50_ms"] is None
    json.dumps(s, allow_nan=False)


def test_return_reward_timing_and_plain_types() -> None:
    r = make_record(
        [False, False, True, True, False],
        rewards=[0.1, 0.2, 0.5, 0.25, 0.125],
        late_ticks=[0, 3, 0, 1, 0],
        latency_s=[0.001, 0.002, 0.003, 0.004, 0.1],
    )
    s = episode_summary(r)
    assert_plain(s)
    json.dumps(s, allow_nan=False)
    assert s["return"] == pytest.approx(1.175)
    assert s["max_reward"] == pytest.approx(0.5)
    assert s["late_steps"] == 2 and s["max_late_ticks"] == 3 and s["n_steps"] == 5
    assert s["policy_latency_p50_ms"] == pytest.approx(3.0, rel=1e-5)
    assert s["policy_latency_p99_ms"] == pytest.approx(np.percentile([1, 2, 3, 4, 100], 99))
    assert s["goal"]["orientation"] == [0.0, 0.0, 0.0, 1.0]
    assert s["goal"]["position"] == pytest.approx([0.01, -0.02, 0.0325])
    assert s["episode_index"] == 0 and s["robot_id"] == 5 and s["end"] == "completed"
    for name in METRICS:
        assert name in s


def test_nan_latency_is_ignored_and_nan_reward_is_null() -> None:
    r = make_record([True, True], rewards=[0.5, float("nan")], latency_s=[0.002, float("nan")])
    s = episode_summary(r)
    assert s["policy_latency_p50_ms"] == pytest.approx(2.0, rel=1e-5)
    assert s["return"] is None
    json.dumps(s, allow_nan=False)


def test_aggregate_mean_std() -> None:
    summaries = [
        episode_summary(make_record([False, True], rewards=[0.0, 1.0], late_ticks=[0, 2])),
        episode_summary(make_record([False, False], rewards=[0.0, 3.0], index=1)),
        episode_summary(
            make_record([True, True], rewards=[2.0, 2.0], index=2, end=EpisodeEnd.CANCELLED)
        ),
    ]
    agg = aggregate(summaries)
    assert_plain(agg)
    assert agg["n_episodes"] == 3 and agg["n_completed"] == 2 and agg["late_steps"] == 1
    for name in METRICS:
        values = [s[name] for s in summaries]
        assert agg[name]["mean"] == pytest.approx(np.mean(values)), name
        assert agg[name]["std"] == pytest.approx(np.std(values)), name
    assert agg["success"]["mean"] == pytest.approx(1 / 3)
    assert agg["return"]["mean"] == pytest.approx(8 / 3)
    assert agg["mean_momentary_success"]["mean"] == pytest.approx(0.5)


def test_momentary_success_curve_bins_and_pools_episodes() -> None:
    """Bins of CURVE_BIN_STEPS steps; a shorter episode's missing bins count as 0."""
    bin_ = CURVE_BIN_STEPS
    # 2.5 bins: not achieved, then achieved from step 1.5 bins on
    first = [False] * bin_ + [False] * (bin_ // 2) + [True] * (bin_ // 2) + [True] * (bin_ // 2)
    second = [True] * bin_  # one bin, then the episode ended (a policy error)
    summaries = [
        episode_summary(make_record(first)),
        episode_summary(make_record(second, index=1, end=EpisodeEnd.POLICY_ERROR)),
    ]
    assert summaries[0]["momentary_success_bins"] == [0.0, 0.5, 1.0]
    assert summaries[1]["momentary_success_bins"] == [1.0]
    agg = aggregate(summaries)
    assert agg["curve_bin_steps"] == bin_
    assert agg["momentary_success_curve"] == pytest.approx([0.5, 0.25, 0.5])
    assert aggregate([])["momentary_success_curve"] == []


def test_aggregate_of_nothing() -> None:
    agg = aggregate([])
    assert agg["n_episodes"] == 0 and agg["success"] == {"mean": None, "std": None}
    json.dumps(agg, allow_nan=False)


def test_write_results_atomic_json(tmp_path: Path) -> None:
    summaries = [episode_summary(make_record([False, True, True], index=i)) for i in range(3)]
    path = tmp_path / "results.json"
    path.write_text("old")
    doc = write_results(path, PUSH, np.int64(5), summaries)
    loaded = json.loads(path.read_text())
    assert loaded == doc
    assert loaded["task"] == "push" and loaded["robot_id"] == 5
    assert len(loaded["episodes"]) == 3
    assert loaded["aggregate"]["success"] == {"mean": 1.0, "std": 0.0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_plot_is_a_non_blank_png(tmp_path: Path) -> None:
    records = [
        make_record([False] * 10 + [True] * 10, index=0),
        make_record([False] * 20, rewards=list(np.linspace(0.5, 0.1, 20)), index=1),
        make_record([True] * 7, index=2, end=EpisodeEnd.POLICY_TIMEOUT),
    ]
    path = tmp_path / "rewards.png"
    plot_rewards(path, records, LIFT)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert float(pixels.std()) > 0.0


def test_plot_without_episodes(tmp_path: Path) -> None:
    path = tmp_path / "rewards.png"
    plot_rewards(path, [], PUSH)
    assert float(imread(path).std()) > 0.0


def test_results_table(tmp_path: Path) -> None:
    summaries = [
        episode_summary(make_record([False, True], index=0, late_ticks=[0, 4])),
        episode_summary(make_record([False, False], index=1, end=EpisodeEnd.ROBOT_ERROR)),
    ]
    doc = write_results(tmp_path / "results.json", PUSH, 5, summaries)
    table = results_table(doc)
    assert isinstance(table, Table)
    assert table.row_count == 3
    text = format_results_table(doc)
    assert "push" in text and "robot 5" in text and "1/2 episodes completed" in text
    assert "robot_error" in text
    assert "0.50 ± 0.50" in text  # success
    assert "1 total" in text
