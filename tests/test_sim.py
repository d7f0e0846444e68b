"""The TrackIO testbed simulator keeps to the paper's layout, to the log format and to the
parameters of its radio profiles."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from fgloc.core.errors import ConfigError
from fgloc.core.records import Altitude, Anchor, Fix, Range, record_time
from fgloc.io.logformat import ReadReport, iter_records, write_records
from fgloc.sim.trackio import SimOutput, TrackioScenario, write_simulation
from fgloc.world.radio import (
    RADIO_NAMES,
    RadioModel,
    RangeChannel,
    Wall,
    gps_errors,
    radio_names,
    radio_profile,
)
from tests.helpers import simulated_testbed


def test_layout_and_groups_follow_the_simulated_testbed() -> None:
    sim = simulated_testbed()
    groups = sorted(n.group for n in sim.nodes)
    assert groups.count("hop1-static") == 3 and groups.count("hop1-walking") == 3
    assert groups.count("hop2-static") == 2 and groups.count("hop2-walking") == 1
    assert sum(isinstance(r, Anchor) for r in sim.records) == 4
    heights = sorted(a.xyz[2] for a in sim.records if isinstance(a, Anchor))
    assert heights[-1] - heights[0] > 2.0  # vertical diversity on the vehicle


def test_hop2_nodes_are_ranged_only_by_other_nodes() -> None:
    sim = simulated_testbed()
    hop2 = {n.id for n in sim.nodes if n.group.startswith("hop2")}
    uav_links = {r.b for r in sim.records if isinstance(r, Range) and r.a == "uav"}
    assert not hop2 & uav_links
    assert any(isinstance(r, Range) and r.a in hop2 for r in sim.records)


def test_rounds_at_six_hertz_and_gps_with_metres_of_error() -> None:
    sim = simulated_testbed()
    uav_times = sorted({r.t for r in sim.records if isinstance(r, Range) and r.a == "uav"})
    assert (
        np.median(np.diff(uav_times)) == np.float64(1 / 6)
        or abs(np.median(np.diff(uav_times)) - 1 / 6) < 1e-9
    )
    truth = {(t.id, round(t.t, 1)): np.array(t.xyz) for t in sim.truth}
    errors = [
        np.linalg.norm(np.array(f.xyz[:2]) - truth[("uav", round(f.t, 1))][:2])
        for f in sim.records
        if isinstance(f, Fix) and ("uav", round(f.t, 1)) in truth
    ]
    assert 0.8 < np.median(errors) < 4.0


def test_piggybacked_hop2_ranges_arrive_late_but_within_a_second() -> None:
    sim = simulated_testbed()
    newest, late = -np.inf, []
    for rec in sim.records:
        t = record_time(rec)
        if t is None:
            continue
        if t < newest:
            late.append(newest - t)
        newest = max(newest, t)
    assert late and max(late) < 1.0
    report = ReadReport()
    stream = io.StringIO()
    write_records(stream, sim.records)
    assert len(list(iter_records(io.StringIO(stream.getvalue()), report, strict=True))) == len(
        sim.records
    )


def test_packet_loss_grows_with_distance() -> None:
    radio = RadioModel()
    probs = [radio.success_prob(d, []) for d in (10.0, 30.0, 38.0, 41.0, 50.0)]
    assert probs == sorted(probs, reverse=True)
    assert probs[0] > 0.95 and probs[-1] == 0.0


def test_indoor_nodes_report_their_floor() -> None:
    sim = simulated_testbed()
    assert {a.id for a in sim.records if isinstance(a, Altitude)} == {n.id for n in sim.nodes[1:]}


def test_simulation_is_reproducible_from_its_seed() -> None:
    a, b = simulated_testbed(seed=5, duration_s=10.0), simulated_testbed(seed=5, duration_s=10.0)
    assert a.records == b.records


# --- radio profiles ---------------------------------------------------------------------------


def _residuals(sim: SimOutput) -> tuple[np.ndarray, np.ndarray]:
    """Each range minus the true distance at its time, and that distance, in log order."""
    where = {n.id: n.trajectory for n in sim.nodes}
    t0, res, dist = sim.scenario.t0_s, [], []
    for r in (r for r in sim.records if isinstance(r, Range)):
        ends = [
            np.array(sim.beacons[i])
            if i in sim.beacons
            else where[i].positions(np.array([r.t - t0]))[0]
            for i in (r.a, r.b)
        ]
        dist.append(float(np.linalg.norm(ends[0] - ends[1])))
        res.append(r.range - dist[-1])
    return np.array(res), np.array(dist)


@pytest.mark.parametrize("name", RADIO_NAMES)
def test_range_errors_of_each_profile_follow_its_parameters(name: str) -> None:
    sim = simulated_testbed(radio=name)
    profile = radio_profile(name)
    ranges = [r for r in sim.records if isinstance(r, Range)]
    assert {r.sigma for r in ranges} == {profile.sigma_m}  # nominal, not NLOS-inflated
    res, dist = _residuals(sim)
    by_key = {(lab.t, lab.a, lab.b): lab for lab in sim.labels}
    assert len(by_key) == len(sim.labels) == len(ranges)
    labels = [by_key[(r.t, r.a, r.b)] for r in ranges]
    parts = np.array([lab.noise_m + lab.nlos_m + lab.outlier_m for lab in labels])
    assert np.abs(res - parts).max() < 1e-3  # the labels say what the log holds
    nlos_walls = np.array([lab.nlos_walls for lab in labels])
    outlier = np.array([lab.outlier_m for lab in labels])
    los = (nlos_walls == 0) & (outlier == 0)
    z = res[los] / (profile.sigma_base_m + profile.sigma_per_m * dist[los])
    assert np.std(z) == pytest.approx(1.0, abs=0.06) and abs(np.mean(z)) < 0.06
    for band in (dist[los] < 18.0, dist[los] > 28.0):  # the noise grows with distance
        assert band.sum() > 300 and np.std(z[band]) == pytest.approx(1.0, abs=0.1)
    assert nlos_walls.sum() / sum(lab.walls for lab in labels) == pytest.approx(
        profile.nlos_share, abs=0.07
    )
    nlos = (nlos_walls > 0) & (outlier == 0)
    assert np.all(res[nlos] > -4 * profile.sigma_at(42.0)) and np.mean(res[nlos]) > 0.05
    beacon = np.array([r.b in sim.beacons for r in ranges])
    expected = profile.outlier_prob * (1 - 0.5 * beacon.mean())
    assert (outlier > 0).mean() == pytest.approx(expected, rel=0.5)
    assert np.all(res[outlier > 0] > profile.outlier_min_m - 1.0)
    assert res.max() < profile.outlier_max_m + 3 * profile.nlos_max_m


@pytest.mark.parametrize("name", RADIO_NAMES)
def test_nlos_excess_is_heavy_tailed_bounded_and_persists_over_its_coherence_time(
    name: str,
) -> None:
    profile = radio_profile(name)
    wall = Wall(0.0, 0.0, 1.0, 0.0, 0.15, 6.0)
    channel = RangeChannel(profile, np.random.default_rng(7))
    dt = profile.nlos_coherence_s / 50
    excess = np.array(
        [channel.measure(k * dt, "uav", "s1", 20.0, [wall])[1].nlos_m for k in range(40_000)]
    )
    mean = profile.nlos_scale * wall.bias_m
    cap = profile.nlos_max_m
    truncated_mean = mean - cap * np.exp(-cap / mean) / (1 - np.exp(-cap / mean))
    assert np.mean(excess > 0) == pytest.approx(profile.nlos_share, abs=0.05)
    assert excess.max() <= cap and excess.min() >= 0.0
    assert np.mean(excess[excess > 0]) == pytest.approx(truncated_mean, rel=0.12)
    changed = np.mean(np.diff(excess) != 0)  # an episode ends with probability dt / coherence
    assert changed < 2 * dt / profile.nlos_coherence_s
    assert changed > 0.5 * dt / profile.nlos_coherence_s * 2 * profile.nlos_share * (
        1 - profile.nlos_share
    )


@pytest.mark.parametrize("name", RADIO_NAMES)
def test_gps_bias_has_the_profile_size_and_time_constant(name: str) -> None:
    profile = radio_profile(name)
    lag = 10
    err = gps_errors(profile, 20_000, profile.gps_tau_s / lag, np.random.default_rng(2))
    bias_var = (0.75 * profile.gps_bias_m) ** 2
    total_var = bias_var + profile.gps_white_m**2
    xy = err[:, :2]
    assert np.std(xy) == pytest.approx(np.sqrt(total_var), rel=0.12)
    corr = np.mean(xy[lag:] * xy[:-lag]) / np.mean(xy * xy)
    assert corr == pytest.approx(np.exp(-1.0) * bias_var / total_var, abs=0.08)


def test_profiles_span_the_ranges_the_issue_asks_for() -> None:
    profiles = [radio_profile(n) for n in RADIO_NAMES]
    assert [p.sigma_m for p in profiles] == sorted(p.sigma_m for p in profiles)
    for p in profiles:
        assert 0.05 <= p.sigma_m <= 0.2 and p.sigma_at(20.0) == pytest.approx(p.sigma_m)
        assert 0.2 <= p.nlos_share <= 0.6 and p.nlos_max_m <= 1.5
        assert 0.005 <= p.outlier_prob <= 0.03 and 0 < p.outlier_min_m < p.outlier_max_m <= 20
        assert 1.0 <= p.gps_bias_m <= 3.0 and 30.0 <= p.gps_tau_s <= 120.0
    assert radio_names("all") == list(RADIO_NAMES)
    with pytest.raises(ConfigError, match="typical"):
        radio_names("clean,stormy")


def test_scenario_overrides_a_profile() -> None:
    sc = TrackioScenario(radio="harsh", range_sigma_m=0.3, outlier_prob=0.0, gps_sigma_m=1.0)
    p = sc.radio_profile()
    assert (p.sigma_m, p.outlier_prob, p.gps_bias_m) == (0.3, 0.0, 1.0)
    assert p.sigma_at(20.0) == pytest.approx(0.3)
    assert p.nlos_share == radio_profile("harsh").nlos_share
    with pytest.raises(ValidationError):
        TrackioScenario(radio="stormy")


def test_a_log_on_an_epoch_clock_is_the_same_run_shifted() -> None:
    base = simulated_testbed(seed=4, duration_s=8.0)
    epoch = simulated_testbed(seed=4, duration_s=8.0, t0_s=1.7e9)
    pairs = list(zip(base.records, epoch.records, strict=True))
    for a, b in pairs:
        assert type(a) is type(b)
        if isinstance(a, Range) and isinstance(b, Range):
            assert (a.a, a.b, a.range) == (b.a, b.b, b.range)
            assert b.t - a.t == pytest.approx(1.7e9, abs=1e-5)
    assert min(t.t for t in epoch.truth) == 1.7e9
    stream = io.StringIO()
    write_records(stream, epoch.records)
    back = list(iter_records(io.StringIO(stream.getvalue()), ReadReport(), strict=True))
    assert [record_time(r) for r in back] == [record_time(r) for r in epoch.records]


def test_labels_stay_out_of_the_log_and_go_to_their_own_file(tmp_path: Path) -> None:
    sim = simulated_testbed(seed=5, duration_s=10.0)
    log_path, _ = write_simulation(sim, tmp_path)
    assert "nlos" not in log_path.read_text()
    rows = [json.loads(line) for line in (tmp_path / "labels.jsonl").read_text().splitlines()]
    ranges = [r for r in sim.records if isinstance(r, Range)]
    assert sorted((row["t"], row["a"], row["b"]) for row in rows) == sorted(
        (r.t, r.a, r.b) for r in ranges
    )
    assert {row["type"] for row in rows} == {"range_label"}
