"""The benchmark harness: the grid's order, the one table printer's layout, the class scores
and the joint online run the benchmarks share."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.bench.harness import (
    Col,
    class_scores,
    grid,
    median_in95,
    pooled,
    table,
    track_joint,
)
from fgloc.core.config import EstimatorConfig
from fgloc.estimator.online import OnlineTracker
from fgloc.eval.metrics import EvalResult
from fgloc.sim.trackio import TrackioScenario, simulate_trackio


def test_grid_simulates_each_scenario_once_and_runs_methods_in_order() -> None:
    simulated: list[tuple[str, int]] = []

    def simulate(profile: str, seed: int) -> str:
        simulated.append((profile, seed))
        return f"{profile}{seed}"

    cells = list(grid(["a", "b"], [1, 2], ["m", "n"], simulate, lambda m, sim: m + sim))
    assert simulated == [("a", 1), ("a", 2), ("b", 1), ("b", 2)]
    assert [c.result for c in cells] == ["ma1", "na1", "ma2", "na2", "mb1", "nb1", "mb2", "nb2"]
    assert (cells[5].profile, cells[5].seed, cells[5].method) == ("b", 1, "n")


def test_pooled_adds_every_seed_into_one_row_per_profile() -> None:
    rows = pooled(["a", "b"], [1, 2, 3], lambda p: [p], lambda row, seed: row.append(seed))
    assert rows == [["a", 1, 2, 3], ["b", 1, 2, 3]]


def test_table_lays_out_fixed_width_columns_with_groups_rule_and_dashes() -> None:
    columns = [
        Col("method", 8, align="<"),
        Col("med", 6, ".2f", group="static"),
        Col("p90", 6, ".2f", group="static"),
        Col("in95", 6, lambda v: f"{100 * v:.0f}%", before=" "),
    ]
    text = table(columns, [["a", 0.123, None, 0.951]], title=["T"], notes=["n"])
    assert text.splitlines() == [
        "T",
        "        -- static --",
        "method     med   p90   in95",
        "-" * 27,
        "a         0.12     -    95%",
        "n",
    ]


def test_table_without_rule_and_as_markdown() -> None:
    assert table([Col("x", 4)], [[1]], rule=False) == "   x\n   1"
    md = table([Col("a"), Col("b")], [["1", None]], markdown=True)
    assert md.splitlines() == ["| a | b |", "|---|---|", "| 1 | - |"]


def test_table_rejects_a_row_of_the_wrong_length() -> None:
    with pytest.raises(ValueError, match="2 values for 1 columns"):
        table([Col("x", 4)], [[1, 2]])


def test_class_scores_pool_a_class_groups_and_leave_out_empty_classes() -> None:
    result = EvalResult(
        [],
        errors_h={"a": np.array([1.0, 2.0, 3.0]), "b": np.array([5.0])},
        nees_h={"a": np.array([1.0, 9.0]), "b": np.array([0.5, 0.2])},
    )
    median, in95 = class_scores(result, {"x": ("a", "b"), "y": ("c",)})
    assert median == {"x": 2.5}  # the median of 1, 2, 3, 5
    assert in95 == {"x": 0.75}  # 9 is beyond chi-square's 5.99 at 95 %, 2 dof
    assert median_in95(0.384, 0.891, 2) == "   0.38/  89%"


def test_track_joint_runs_the_joint_graph_whatever_engine_the_config_names() -> None:
    sim = simulate_trackio(TrackioScenario(seed=1, duration_s=4.0))
    config = EstimatorConfig()
    decoupled = config.model_copy(
        update={"online": config.online.model_copy(update={"engine": "decoupled"})}
    )
    estimates, tracker = track_joint(sim.records, decoupled)
    assert isinstance(tracker, OnlineTracker)
    again, _ = track_joint(sim.records, config)
    assert estimates and [e.xyz for e in estimates] == [e.xyz for e in again]


def test_the_speed_bench_clock_gives_the_rate_over_the_first_and_last_tenth(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """100 records a round; the first half of the rounds at 1 ms each, the second at 4 ms:
    the start rate is 4x the end rate."""
    from fgloc.bench import speed

    now = [0.0]
    monkeypatch.setattr(speed.time, "perf_counter", lambda: now[0])
    clock = speed._Clock()
    for k in range(100):
        now[0] += 0.001 if k < 50 else 0.004
        clock(100)
    start, end = clock.rates()
    assert start == pytest.approx(1e5) and end == pytest.approx(2.5e4)
