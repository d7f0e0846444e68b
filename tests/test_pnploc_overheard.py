"""PnPLoc's TDoA from an overheard TWR exchange (eq. 1-3), against an exchange simulated on
three drifting clocks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fgloc.core.records import Altitude, Anchor, Tdoa, TwrOverheard
from fgloc.pipeline.loop import SYSTEMS
from fgloc.systems.pnploc.overheard import (
    C_MPS,
    Rejected,
    rho_from_exchange,
    tdoa_from_overheard,
)

FORMULATIONS = ("eq1", "eq2", "eq3")
MAX_PPM = 20e-6  # IEEE 802.15.4's bound on a UWB clock's drift


def exchange(
    world_a: np.ndarray,
    world_b: np.ndarray,
    world_tag: np.ndarray,
    delay_a_s: float,
    delay_b_s: float,
    drift: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> TwrOverheard:
    """POLL A->B at 0, RESPONSE after B's delay, FINAL after A's; each device measures its
    intervals on its own clock, (1 + drift) times the true ones."""
    drift_a, drift_b, drift_t = drift
    rho = np.linalg.norm(world_b - world_a) / C_MPS
    rho_at = np.linalg.norm(world_tag - world_a) / C_MPS
    rho_bt = np.linalg.norm(world_tag - world_b) / C_MPS
    response_tx = rho + delay_b_s
    response_at_a = response_tx + rho
    final_tx = response_at_a + delay_a_s
    tag_poll, tag_response, tag_final = rho_at, response_tx + rho_bt, final_tx + rho_at
    return TwrOverheard(
        t=1.0,
        tag="tag",
        a="A",
        b="B",
        ra=(1 + drift_a) * response_at_a,
        da=(1 + drift_a) * delay_a_s,
        rb=(1 + drift_b) * (final_tx + rho - response_tx),
        db=(1 + drift_b) * delay_b_s,
        rt1=(1 + drift_t) * (tag_response - tag_poll),
        rt2=(1 + drift_t) * (tag_final - tag_response),
    )


def true_tdoa_m(world_a: np.ndarray, world_b: np.ndarray, world_tag: np.ndarray) -> float:
    return float(np.linalg.norm(world_b - world_tag) - np.linalg.norm(world_a - world_tag))


point = st.tuples(*(st.floats(-15.0, 15.0),) * 2, st.floats(0.0, 10.0)).map(np.array)
delay = st.floats(100e-6, 5e-3)
ppm = st.floats(-MAX_PPM, MAX_PPM)


def _apart(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.linalg.norm(a - b) > 0.5)


@settings(max_examples=300, deadline=None)
@given(point, point, point, delay, delay)
def test_without_drift_every_formulation_recovers_the_tdoa(a, b, tag, d_a, d_b) -> None:  # type: ignore[no-untyped-def]
    if not _apart(a, b):
        return
    rec = exchange(a, b, tag, d_a, d_b)
    truth = true_tdoa_m(a, b, tag)
    for anchors in ({"A": a, "B": b}, None):  # rho from positions, then from the exchange
        for formulation in FORMULATIONS:
            out = tdoa_from_overheard(rec, anchors, formulation)
            assert isinstance(out, Tdoa), out
            assert abs(out.tdoa - truth) < 1e-6, formulation


@settings(max_examples=300, deadline=None)
@given(point, point, point, delay, delay, ppm, ppm, ppm)
def test_with_20_ppm_on_every_clock_the_error_is_millimetres(  # type: ignore[no-untyped-def]
    a, b, tag, d_a, d_b, drift_a, drift_b, drift_t
) -> None:
    """The drift's error is a drift times a time of flight: within 40 ppm of |T_AB| + rho_AB
    (under 2 mm across a 30 m x 30 m x 10 m space), whatever the response delays."""
    if not _apart(a, b):
        return
    rec = exchange(a, b, tag, d_a, d_b, (drift_a, drift_b, drift_t))
    truth = true_tdoa_m(a, b, tag)
    bound_m = 2 * MAX_PPM * (abs(truth) + np.linalg.norm(b - a)) + 1e-9
    for anchors in ({"A": a, "B": b}, None):
        for formulation in FORMULATIONS:
            out = tdoa_from_overheard(rec, anchors, formulation)
            assert isinstance(out, Tdoa), out
            assert abs(out.tdoa - truth) <= bound_m, formulation
            assert abs(out.tdoa - truth) < 2e-3


def test_the_anchors_time_of_flight_comes_from_the_exchange() -> None:
    a, b = np.zeros(3), np.array([21.0, 7.0, 2.0])
    rec = exchange(a, b, np.array([5.0, 5.0, 1.0]), 3e-4, 2e-3, (15e-6, -18e-6, 5e-6))
    rho_m = C_MPS * rho_from_exchange(rec.ra, rec.da, rec.rb, rec.db)
    assert abs(rho_m - np.linalg.norm(b)) < 1e-3


def _good() -> TwrOverheard:
    return exchange(np.zeros(3), np.array([20.0, 0, 0]), np.array([4.0, 6.0, 1.0]), 5e-4, 8e-4)


def test_a_missing_or_negative_interval_is_rejected_with_its_name() -> None:
    rec = _good()
    for name, value in (("rt1", -1e-4), ("db", 0.0), ("ra", float("nan"))):
        out = tdoa_from_overheard(replace(rec, **{name: value}))
        assert isinstance(out, Rejected) and name in out.reason


def test_round_trips_that_disagree_are_rejected() -> None:
    rec = _good()
    out = tdoa_from_overheard(replace(rec, rt2=rec.rt2 + 1e-6))
    assert isinstance(out, Rejected) and "round trip" in out.reason


def test_a_tdoa_longer_than_the_anchors_distance_is_rejected() -> None:
    rec = _good()
    shift = 2.5 * 20.0 / C_MPS  # the tag's two intervals traded: the same round trip
    out = tdoa_from_overheard(replace(rec, rt1=rec.rt1 + shift, rt2=rec.rt2 - shift))
    assert isinstance(out, Rejected) and "exceeds the anchors' distance" in out.reason


def _overheard_log(world_tag: np.ndarray, seconds: float) -> list:  # type: ignore[type-arg]
    """Four anchors taking turns at TWR, every exchange overheard by a static tag."""
    corners = [np.array(c, float) for c in ((0, 0, 2.5), (24, 0, 3.0), (24, 28, 2.0), (0, 28, 3.5))]
    anchors = [Anchor(f"a{i}", tuple(c)) for i, c in enumerate(corners)]  # type: ignore[arg-type]
    pairs = [(i, j) for i in range(4) for j in range(4) if i != j]
    records: list = list(anchors)  # type: ignore[type-arg]
    for k, t in enumerate(np.arange(0.0, seconds, 0.05)):
        i, j = pairs[k % len(pairs)]
        rec = exchange(corners[i], corners[j], world_tag, 4e-4, 6e-4, (8e-6, -12e-6, 3e-6))
        records.append(replace(rec, t=float(t), a=f"a{i}", b=f"a{j}"))
        if k % 20 == 3:  # its height, as a barometer or a known floor gives it
            records.append(Altitude(float(t), "tag", float(world_tag[2]), 0.1))
    return records


def test_a_tag_hearing_only_overheard_exchanges_enters_and_is_tracked() -> None:
    """No range, no fix: the tag enters from its TDoAs' fit (its height known: the anchors
    lie near one plane, which mirrors it) and stays tracked on them; a broken exchange is
    counted by its fault (the joint graph and the decoupled engine)."""
    from fgloc.core.config import EstimatorConfig
    from fgloc.estimator.decoupled import DecoupledTracker
    from fgloc.estimator.online import OnlineTracker
    from fgloc.estimator.rounds import iter_rounds

    world_tag = np.array([9.0, 13.0, 1.2])
    records = _overheard_log(world_tag, 12.0)
    records.insert(30, replace(records[30], rt1=-1.0))  # type: ignore[arg-type]
    for tracker in (
        OnlineTracker(EstimatorConfig(), plugins=SYSTEMS),
        DecoupledTracker(EstimatorConfig(), plugins=SYSTEMS),
    ):
        estimates = [e for r in iter_rounds(records, 1 / 6) for e in tracker.update(r).estimates]
        late = [e for e in estimates if e.id == "tag" and e.t > 4.0]
        measured = [e for e in late if not e.extra.get("coasted")]
        assert len(measured) > 0.8 * len(late) > 10  # on its TDoAs, not coasting
        assert np.linalg.norm(np.subtract(late[-1].xyz[:2], world_tag[:2])) < 0.05
        counts = tracker.counts()
        assert counts["nodes entered from TDoAs"] == 1
        assert counts["unused: twr_overheard with an interval missing or not positive"] == 1
        assert counts["converted: twr_overheard to tdoa"] > 200


def test_the_tdoa_fit_over_a_window_finds_a_walking_tags_point_and_velocity() -> None:
    from fgloc.systems.pnploc.entry import solve_tdoa_position

    rng = np.random.default_rng(4)
    corners = np.array([(0, 0, 2.5), (24, 0, 3.0), (24, 28, 2.0), (0, 28, 3.5), (12, 14, 1.8)])
    pairs = [(i, j) for i in range(5) for j in range(5) if i < j] * 12
    t_s = np.sort(rng.uniform(0.0, 2.0, len(pairs)))
    world_v = np.array([1.1, -0.6, 0.0])
    tag_at = np.array([8.0, 10.0, 1.2]) + (t_s - 1.0)[:, None] * world_v
    world_a, world_b = corners[[i for i, _ in pairs]], corners[[j for _, j in pairs]]
    tdoa = np.array(
        [true_tdoa_m(a, b, p) for a, b, p in zip(world_a, world_b, tag_at, strict=True)]
    )
    sigma = np.full(len(tdoa), 0.05)
    noisy = tdoa + rng.normal(0.0, 0.05, len(tdoa))
    fix = solve_tdoa_position(world_a, world_b, noisy, sigma, z_fixed_m=1.2, t_s=t_s)
    assert fix is not None and fix.world_v is not None
    assert np.linalg.norm(fix.world_p[:2] - [8.0, 10.0]) < 0.05
    assert np.linalg.norm(fix.world_v - world_v) < 0.1
    # a static fit of the same window leaves the walk in its residuals: refused
    assert solve_tdoa_position(world_a, world_b, noisy, sigma, z_fixed_m=1.2) is None


def test_the_tdoa_fit_finds_the_point_and_refuses_what_does_not_fit() -> None:
    from fgloc.systems.pnploc.entry import solve_tdoa_position

    corners = np.array([(0, 0, 2.5), (24, 0, 3.0), (24, 28, 2.0), (0, 28, 3.5)], float)
    pairs = [(i, j) for i in range(4) for j in range(4) if i < j]
    tag = np.array([17.0, 6.0, 1.0])
    world_a, world_b = corners[[i for i, _ in pairs]], corners[[j for _, j in pairs]]
    tdoa = np.array([true_tdoa_m(a, b, tag) for a, b in zip(world_a, world_b, strict=True)])
    sigma = np.full(len(tdoa), 0.05)
    # four anchors give three independent TDoAs: in 3-D nothing would test the fit
    assert solve_tdoa_position(world_a, world_b, tdoa, sigma) is None
    fifth = np.array([12.0, 14.0, 5.0])  # a fifth anchor, higher: the point is determined
    world_a5, world_b5 = np.vstack([world_a, corners[:1]]), np.vstack([world_b, fifth[None]])
    tdoa5 = np.append(tdoa, true_tdoa_m(corners[0], fifth, tag))
    five = solve_tdoa_position(world_a5, world_b5, tdoa5, np.full(7, 0.05))
    assert five is not None and not five.ambiguous and np.linalg.norm(five.world_p - tag) < 1e-3
    flat = world_a5.copy(), world_b5.copy()  # five anchors in one plane: mirrored through it
    for ends in flat:
        ends[:, 2] = 3.0
    tdoa_flat = np.array([true_tdoa_m(a, b, tag) for a, b in zip(*flat, strict=True)])
    mirrored = solve_tdoa_position(*flat, tdoa_flat, np.full(7, 0.05))
    assert mirrored is not None and mirrored.ambiguous
    fix = solve_tdoa_position(world_a, world_b, tdoa, sigma, z_fixed_m=1.0)  # a known height
    assert fix is not None and not fix.ambiguous
    assert np.linalg.norm(fix.world_p - tag) < 1e-3
    assert np.all(np.linalg.eigvalsh(fix.cov_p[:2, :2]) > 0)
    one_off = tdoa + np.array([0, 0, 3.0, 0, 0, 0])  # a misdetected path: set aside
    robust = solve_tdoa_position(world_a, world_b, one_off, sigma, z_fixed_m=1.0)
    assert robust is not None and robust.outliers == 1
    assert np.linalg.norm(robust.world_p - tag) < 1e-3
    broken = tdoa + np.array([0, 2.0, 3.0, 0, -2.5, 0])  # half of them off: no point fits
    assert solve_tdoa_position(world_a, world_b, broken, sigma, z_fixed_m=1.0) is None
    assert solve_tdoa_position(world_a[:2], world_b[:2], tdoa[:2], sigma[:2]) is None
    # pairs (0,1) and (2,3) only: two independent TDoAs for two unknowns, however many
    apart = [k for k, (i, j) in enumerate(pairs) if (i, j) in ((0, 1), (2, 3))] * 10
    undetermined = solve_tdoa_position(
        world_a[apart], world_b[apart], tdoa[apart], sigma[apart], z_fixed_m=1.0
    )
    assert undetermined is None
