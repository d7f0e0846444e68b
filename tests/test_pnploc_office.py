"""The office space, the TDoA noise families, and the tag's decision units of issue 24 (noise
scale, arrival weights, anchor check, a scaled entry)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Estimate, Tdoa
from fgloc.estimator.rounds import drive
from fgloc.io.logformat import read_log
from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc, write_pnploc
from fgloc.sim.pnploc_noise import NOISE_FAMILIES, noise_specs, parse_noise
from fgloc.systems.pnploc.anchor_check import AnchorCheck
from fgloc.systems.pnploc.arrivals import anchor_weights
from fgloc.systems.pnploc.entry import solve_tdoa_position
from fgloc.systems.pnploc.fleet import TagFleet
from fgloc.systems.pnploc.noise_scale import NoiseScale
from fgloc.world.spaces import SPACES


def test_the_office_is_60_by_40_with_ten_ceiling_anchors_and_a_4_hz_schedule() -> None:
    office = SPACES["office"]()
    assert office.area_m2 == pytest.approx(2400.0)
    assert len(office.anchors) == 10 and len({p[2] for p in office.anchors.values()}) == 1
    assert all(office.contains(x, y) for x, y in office.route + office.spots)
    sim = simulate_pnploc(PnplocScenario(space="office", duration_s=1.0, n_static=1))
    assert sim.schedule.update_hz == pytest.approx(4.0)
    assert max(len(c.responders) for c in sim.schedule.cycles) == 5


@pytest.mark.parametrize("family", NOISE_FAMILIES)
def test_each_family_changes_the_errors_only_and_round_trips(family: str, tmp_path: Path) -> None:
    base = PnplocScenario(space="office", duration_s=1.0, n_walking=0, n_static=1, seed=3)
    plain, noisy = simulate_pnploc(base), simulate_pnploc(base.model_copy(update={"noise": family}))
    assert len(plain.overheard) == len(noisy.overheard)  # the same messages heard
    a = np.array([r.tdoa for r in plain.tdoa if isinstance(r, Tdoa)])
    b = np.array([r.tdoa for r in noisy.tdoa if isinstance(r, Tdoa)])
    assert len(a) > 50 and len(b) > 0.9 * len(a)  # a gross error can fail the exchange checks
    assert len(a) != len(b) or not np.array_equal(a, b)
    paths = write_pnploc(noisy, tmp_path)
    assert read_log(paths[0])[0] == noisy.overheard


def test_no_family_is_the_profiles_run_and_a_bad_one_is_a_config_error() -> None:
    sc = PnplocScenario(space="atrium", duration_s=1.0, n_static=1)
    assert (
        simulate_pnploc(sc).overheard
        == simulate_pnploc(sc.model_copy(update={"noise": None})).overheard
    )
    assert str(parse_noise("outliers@2")) == "outliers@2" and parse_noise("profile") is None
    assert [str(s) for s in noise_specs("tuning")] == list(NOISE_FAMILIES[:-1])
    for bad in ("nlos", "gaussian@-1", "gaussian@x"):
        with pytest.raises(ConfigError):
            parse_noise(bad)


def test_the_noise_scale_finds_a_wrong_sigma_and_ignores_a_late_minority() -> None:
    rng = np.random.default_rng(1)
    # 30 % late by 2-8 m: the lower quartile puts the core's variance at 2.1 (in theory
    # 2.08); the mean square would be 9.4
    for actual, mix, expect in ((2.0, 0.0, 4.0), (1.0, 0.0, 1.0), (1.0, 0.3, 2.1)):
        scale, seen = NoiseScale(tau_s=2.0), []
        for k in range(300):
            r = rng.normal(0.0, actual, 40)
            late = rng.random(40) < mix
            r[late] += rng.uniform(2.0, 8.0, int(late.sum()))
            seen.append(scale.observe(0.25 * k, r, np.full(40, scale.scale)))
        assert np.mean(seen[100:]) == pytest.approx(expect, rel=0.25)


def _ring(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    q = -np.column_stack([np.cos(angles), np.sin(angles)])
    ia, ib = (
        np.array([i for i in range(n) for j in range(n) if i < j]),
        np.array([j for i in range(n) for j in range(n) if i < j]),
    )
    return q, ia, ib


def test_arrival_weights_find_the_anchor_whose_arrivals_are_late() -> None:
    q, ia, ib = _ring(8)
    rng = np.random.default_rng(2)
    excess = np.zeros(8)
    excess[3] = 1.0  # anchor 3's arrival is 1 m late: every TDoA with it is off
    innovation = excess[ib] - excess[ia] + rng.normal(0.0, 0.02, len(ia))
    w = anchor_weights(ia, ib, innovation, q, 0.1)
    with_3 = (ia == 3) | (ib == 3)
    assert w[with_3].max() < 0.1 and w[~with_3].min() > 0.8
    few = anchor_weights(ia[:3], ib[:3], innovation[:3], q, 0.1)  # 4 anchors: no redundancy
    assert np.all(few == 1.0)


def test_the_anchor_check_flags_the_anchor_off_its_survey_and_no_other() -> None:
    rng = np.random.default_rng(3)
    clean, off = AnchorCheck(), AnchorCheck()
    for _ in range(60):
        e = rng.normal(0.0, 0.15, 8)
        clean.observe([f"A{i}" for i in range(8)], e)
        e[5] += rng.uniform(1.5, 3.0)
        off.observe([f"A{i}" for i in range(8)], e)
    assert not clean.suspects and set(off.suspects) == {"A5"}
    assert "A5" in off.describe("A5", "A5")


def test_an_entry_with_a_scale_takes_tdoas_noisier_than_declared() -> None:
    rng = np.random.default_rng(4)
    anchors = np.array([[0, 0, 3], [20, 0, 3], [20, 20, 3], [0, 20, 3], [10, -2, 3], [22, 10, 3]])
    ia, ib = np.array([0, 0, 0, 0, 0, 1, 2, 3] * 8), np.array([1, 2, 3, 4, 5, 2, 3, 4] * 8)
    p = np.array([8.0, 11.0, 1.2])
    true = np.linalg.norm(anchors[ib] - p, axis=1) - np.linalg.norm(anchors[ia] - p, axis=1)
    tdoa = true + rng.normal(0.0, 0.6, len(true))  # four times the declared 0.15 m
    sigma = np.full(len(tdoa), 0.15)
    args = (anchors[ia].astype(float), anchors[ib].astype(float), tdoa, sigma, 1.2)
    assert solve_tdoa_position(*args) is None
    fix = solve_tdoa_position(*args, max_scale=25.0)
    assert fix is not None and np.linalg.norm(fix.world_p[:2] - p[:2]) < 0.5
    assert 8.0 < fix.scale < 25.0


def test_a_tag_reports_an_anchor_3_m_off_its_survey_and_still_localises() -> None:
    sc = PnplocScenario(
        space="office",
        duration_s=20.0,
        n_walking=0,
        n_static=1,
        survey_error={"A2": (3.0, 0.0, 0.0)},
    )
    sim = simulate_pnploc(sc)
    fleet = TagFleet(EstimatorConfig())
    last: list[Estimate] = []
    for _, out, _ in drive(lambda r: fleet.update(r).estimates, sim.overheard, 0.25):
        last = out or last
    warned = [w for w in fleet.warnings() if "its arrivals" in w]
    assert warned and all(w.startswith("anchor 'A2'") for w in warned)
    truth = np.array(sim.truth[-1].xyz)
    assert np.linalg.norm(np.array(last[-1].xyz)[:2] - truth[:2]) < 0.5


def test_a_static_tag_under_nlos_enters_the_graph_at_a_fitted_noise_scale() -> None:
    """In a room of the office, with NLOS on 40 % of the wall crossings (drawn per arrival),
    a static tag's TDoAs never fitted one track at their declared sigmas, and it stayed
    pending; the entry that fits their noise scale (up to 25 in variance) lets it in."""
    from fgloc.estimator.online import OnlineTracker
    from fgloc.estimator.rounds import iter_rounds
    from fgloc.pipeline.loop import SYSTEMS

    sc = PnplocScenario(space="office", duration_s=15.0, n_walking=0, noise="nlos-iid", seed=1)
    sim = simulate_pnploc(sc)
    entered = {}
    for scale in (1.0, 25.0):
        config = EstimatorConfig.model_validate({"tdoa": {"entry_max_scale": scale}})
        tracker = OnlineTracker(config, plugins=SYSTEMS)
        for rnd in iter_rounds(sim.overheard, 0.25):
            tracker.update(rnd)
        entered[scale] = sorted(s.node_id for s in tracker.status() if s.state == "tracking")
    assert entered[1.0] == [] and entered[25.0] == ["static1", "static2"]
