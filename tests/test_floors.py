"""Floor finding (TrackIO §3.5): the height fit, the floor posterior, the finder on the
simulated sweep, a sweep that misses a floor, bad input, and the CLI."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Altitude, Anchor, Range
from fgloc.systems.trackio.floors import (
    Building,
    FloorFinder,
    _missed_by,
    floor_probabilities,
    heights_from,
    with_floor,
    with_heights,
)
from fgloc.systems.trackio.sweepfit import fit_height
from tests.helpers import hover_sweep_ranges, simulated_sweep

BUILDING = Building((6.0, 9.5, 13.0))


def test_floor_posterior_of_a_height_in_a_band_and_between_bands() -> None:
    p = floor_probabilities(11.1, 0.3, BUILDING)
    assert p[1] > 0.999 and abs(p.sum() - 1.0) < 1e-9
    # midway between floor 1's band top (8.0) and floor 2's bottom (9.7): split evenly
    p = floor_probabilities(8.85, 0.5, BUILDING)
    assert abs(p[0] - p[1]) < 1e-6 and p[2] < 1e-6
    assert floor_probabilities(11.1, 3.0, BUILDING).max() < 0.6  # a wide height: no floor


def test_building_rejects_floors_out_of_order_or_too_close() -> None:
    with pytest.raises(ConfigError):
        Building((9.5, 6.0))
    with pytest.raises(ConfigError):
        Building((6.0, 7.0))  # closer than the 1.8 m carry band
    with pytest.raises(ConfigError):
        Building((6.0, 9.5), carry_lo_m=2.0, carry_hi_m=1.0)


def test_height_of_a_static_node_from_a_hover_sweep() -> None:
    fit = fit_height(hover_sweep_ranges(20.0, 11.1), 7.1, None)
    assert fit is not None and not fit.moving
    assert 0.02 < fit.sigma_z_m < 0.08
    assert abs(fit.z_m - 11.1) < 3.0 * fit.sigma_z_m
    assert abs(fit.knot_rho_m[0] - 20.0) < 0.05


def test_height_of_a_walker_crossing_in_front_of_the_hover() -> None:
    data = hover_sweep_ranges(20.0, 11.1, walk_mps=1.3, seed=1)
    still = fit_height(data, 11.1, None)
    walk = fit_height(data, 11.1, 0.01)
    assert still is not None and walk is not None and walk.moving
    assert still.chi2_dof > 5.0  # standing still does not explain a walker
    assert abs(walk.z_m - 11.1) < 0.2
    assert walk.sigma_z_m < 0.3


def test_floors_of_the_simulated_sweep_clean() -> None:
    sim = simulated_sweep(1, "clean")
    report = FloorFinder(Building(tuple(sim.floor_z_m))).find(sim.records)
    assert abs(report.sweep_t[1] - sim.sweep_end_s) < 0.5  # the hover's end
    found = {n: v for n, v in report.nodes.items() if v.floor is not None}
    assert len(report.nodes) == 27
    assert len(found) >= 10  # the bench: 60 % of the nodes the UAV reaches on clean
    assert all(v.floor == sim.floor_of[n] for n, v in found.items())
    static = [n for n in sim.floor_of if "-s" in n]
    assert sum(n in found for n in static) >= 8
    for n, v in found.items():
        assert v.prob >= 0.95
        true_z = sim.floor_z_m[sim.floor_of[n]] + 1.6
        assert abs((v.z_m or 0.0) - true_z) < 3.0 * (v.sigma_z_m or 0.0)
    out_of_reach = [v for n, v in report.nodes.items() if "-d" in n or "-m" in n]
    assert all(v.floor is None and "ranges to the UAV" in v.reason for v in out_of_reach)


def test_a_sweep_that_misses_the_top_floor_leaves_it_undetermined() -> None:
    sim = simulated_sweep(1, "clean", sweep_floors=2)
    report = FloorFinder(Building(tuple(sim.floor_z_m))).find(sim.records)
    top = [n for n, k in sim.floor_of.items() if k == 2]
    assert all(report.nodes[n].floor is None for n in top)
    reached = [report.nodes[n] for n in top if report.nodes[n].fit is not None]
    assert reached and all("did not pass its height" in v.reason for v in reached)
    for v in reached:  # the margin that decided it, and how much higher to sweep
        said = re.search(
            r"ranged it from ([\d.]+) to ([\d.]+) m; it must pass it by 1 sigma \(([\d.]+) m\) "
            r"either way: sweep up to at least ([\d.]+) m \(([\d.]+) m higher\)$",
            v.reason,
        )
        assert said is not None, v.reason
        hi, margin, target, more = (float(x) for x in said.groups()[1:])
        assert margin == pytest.approx(v.sigma_z_m, abs=0.05) and more > 0.0
        assert target == pytest.approx(hi + more, abs=0.11)
        assert target >= (v.z_m or 0.0) + margin - 0.1
    others = [n for n, k in sim.floor_of.items() if k < 2 and report.nodes[n].floor is not None]
    assert len(others) >= 4 and all(report.nodes[n].floor == sim.floor_of[n] for n in others)


def test_a_missed_height_says_how_much_lower_to_sweep_or_nothing_when_passed() -> None:
    assert _missed_by(5.0, 1.0, 5.5, 20.0) == (
        "it must pass it by 1 sigma (1.0 m) either way: sweep down to at most 4.0 m (1.5 m lower)"
    )
    assert _missed_by(5.0, 1.0, 4.0, 6.0) == ""  # exactly a sigma each way passes
    both = _missed_by(5.0, 1.0, 4.5, 5.5)
    assert "up to at least 6.0 m (0.5 m higher) and down to at most 4.0 m (0.5 m lower)" in both


def test_no_uav_in_the_log_is_a_config_error() -> None:
    records = [Anchor("a", (0.0, 0.0, 0.0)), Range(0.0, "a", "n", 5.0, 0.1)]
    with pytest.raises(ConfigError, match="no node with fix records"):
        FloorFinder(BUILDING).find(records)
    with pytest.raises(ConfigError):
        FloorFinder(BUILDING, min_prob=0.4)


def test_heights_go_in_once_per_window_and_in_time_order() -> None:
    sim = simulated_sweep(1, "clean")
    report = FloorFinder(Building(tuple(sim.floor_z_m))).find(sim.records)
    cfg = EstimatorConfig()
    heights = heights_from(report, 100.0, 110.0, cfg)
    found = [n for n in report.nodes.values() if n.floor is not None]
    assert len(heights) == 10 * len(found)
    h = next(a for a in heights if a.id == found[0].node_id)
    assert h.sigma == pytest.approx(found[0].sigma_z_m * np.sqrt(cfg.online.lag_s), abs=2e-3)
    stream = [Range(99.5, "a", "b", 1.0), Range(100.5, "a", "b", 1.0), Range(100.2, "a", "b", 1.0)]
    merged = list(with_heights(stream, [Altitude(100.0, "b", 7.6, 0.3)]))
    assert [type(r).__name__ for r in merged] == ["Range", "Altitude", "Range", "Range"]
    node = found[0]
    from fgloc.core.records import Estimate

    est = with_floor(Estimate(1.0, node.node_id, (0.0, 0.0, 0.0)), report)
    assert est.extra["floor"] == (node.floor or 0) + 1 and est.extra["floor_prob"] >= 0.95


def test_cli_simulate_sweep_then_floors(tmp_path: Path) -> None:
    runner = CliRunner()
    sim_dir, run_dir = tmp_path / "sim", tmp_path / "run"
    res = runner.invoke(
        app,
        [
            "simulate",
            "sweep",
            "--out",
            str(sim_dir),
            "--floors",
            "2",
            "--duration",
            "22",
            "--radio",
            "clean",
        ],
    )
    assert res.exit_code == 0, res.output
    building = json.loads((sim_dir / "building.json").read_text())
    assert building["floor_z_m"] == [6.0, 9.5]
    log = (sim_dir / "log.jsonl").read_text()
    assert '"altitude"' not in log
    res = runner.invoke(
        app,
        [
            "floors",
            str(sim_dir / "log.jsonl"),
            "--building",
            str(sim_dir / "building.json"),
            "--out",
            str(run_dir),
            "--no-track",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((run_dir / "floors.json").read_text())
    assert doc["found"] >= 4 and doc["found"] + doc["undetermined"] == 18
    for node_id, node in doc["nodes"].items():
        if node["floor"] is not None:
            assert node["floor"] - 1 == building["true_floor"][node_id]
        else:
            assert node["reason"]
    res = runner.invoke(
        app,
        [
            "floors",
            str(sim_dir / "log.jsonl"),
            "--building",
            str(sim_dir / "scenario.json"),
            "--out",
            str(run_dir),
        ],
    )
    assert isinstance(res.exception, ConfigError)  # not a building file: exit code 2 in main
    assert "floor_z_m" in str(res.exception)


def test_floors_out_of_the_uavs_reach_through_the_found_ones() -> None:
    from fgloc.bench.harness import track_joint
    from fgloc.systems.trackio.multihop import multihop_floors

    sim = simulated_sweep(1, "clean", track_s=8.0)  # 8 s of tracking: 8 found by multi-hop
    cfg = EstimatorConfig()
    report = FloorFinder(Building(tuple(sim.floor_z_m)), cfg).find(sim.records)
    t_end = sim.scenario.t0_s + sim.scenario.duration_s
    heights = heights_from(report, report.sweep_t[1], t_end, cfg)
    estimates, _ = track_joint(with_heights(sim.records, heights), cfg)
    after = multihop_floors(report, sim.records, estimates, cfg)
    hop = [v for n, v in after.nodes.items() if v.via == "multi-hop" and v.floor is not None]
    assert len(hop) >= 3
    assert all(v.floor == sim.floor_of[v.node_id] for v in hop)
    for n, v in report.nodes.items():  # what the sweep found stays
        if v.floor is not None:
            assert after.nodes[n].floor == v.floor
    undetermined = [v for v in after.nodes.values() if v.floor is None]
    assert all(v.reason for v in undetermined)
