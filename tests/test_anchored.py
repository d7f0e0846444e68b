"""Nodes that range fixed anchors only (`fgloc.estimator.anchored`): which nodes it takes, its
acceleration factor, the anchors' plane, the batch NLOS mixture, and a simulated drone among
four anchors at one height with a delay per anchor: heights, the mirror, the region."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np
import pytest

from fgloc.bench.drone import _scores
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Fix, Range, Region
from fgloc.estimator.anchored import anchored_nodes, height_bounds, smooth_anchored
from fgloc.estimator.anchoredgraph import acceleration_factor, plane_of
from fgloc.estimator.batchnlos import fit_mixture, link_shares
from fgloc.estimator.bodygraph import x_key
from fgloc.sim.drone import DroneScenario, simulate_drone


def test_the_nodes_taken_are_those_that_range_anchors_only() -> None:
    records = [
        Anchor("A", (0.0, 0.0, 0.0)),
        Anchor("B", (5.0, 0.0, 0.0)),
        Range(0.0, "A", "n1", 2.0),
        Range(0.0, "n2", "B", 2.0),
        Range(0.0, "A", "n3", 2.0),
        Range(0.0, "n3", "n4", 1.0),  # a peer range: n3 and n4 are not anchored only
        Range(0.0, "B", "n5", 2.0),
        Fix(0.0, "n5", (1.0, 1.0, 1.0), 1.0),  # a fix: n5 is not either
        Range(0.0, "A", "B", 5.0),  # between anchors: nobody's
    ]
    assert anchored_nodes(records, {"A", "B"}) == {"n1", "n2"}


def test_height_bounds_are_the_tightest_of_the_inside_regions_that_apply() -> None:
    square = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
    regions = [
        Region(square, True, z_min=0.0, z_max=3.0),
        Region(square, True, z_min=0.5, applies_to=("d",)),
        Region(square, False, z_min=2.0),  # outside: says nothing of heights inside
        Region(square, True, z_max=2.5, applies_to=("other",)),
    ]
    assert height_bounds(regions, "d") == (0.5, 3.0)
    assert height_bounds(regions, "e") == (0.0, 3.0)


def test_the_acceleration_factor_is_the_change_of_velocity_over_its_sigma() -> None:
    rng = np.random.default_rng(3)
    p = rng.normal(size=(3, 3))
    dt0, dt1, q = 0.1, 0.25, 0.7
    values = gtsam.Values()
    for i in range(3):
        values.insert(x_key(i), gtsam.Pose3(gtsam.Rot3(), p[i]))
    factor = acceleration_factor(1, dt0, dt1, q)
    dv = (p[2] - p[1]) / dt1 - (p[1] - p[0]) / dt0
    sigma2 = q**2 * 0.5 * (dt0 + dt1)
    assert factor.error(values) == pytest.approx(0.5 * float(dv @ dv) / sigma2, rel=1e-9)

    # its Jacobian (whitened, translation columns) against numerical derivatives of dv / sigma
    def white(q_p: np.ndarray) -> np.ndarray:
        return ((q_p[2] - q_p[1]) / dt1 - (q_p[1] - q_p[0]) / dt0) / np.sqrt(sigma2)

    jac, _ = factor.linearize(values).jacobian()
    step = 1e-6
    for i in range(3):
        for k in range(3):
            moved = p.copy()
            moved[i, k] += step
            numeric = (white(moved) - white(p)) / step
            assert np.allclose(jac[:, 6 * i + 3 + k], numeric, atol=1e-5)
        assert np.allclose(jac[:, 6 * i : 6 * i + 3], 0.0)  # the rotations: unused


def test_the_plane_of_anchors_and_its_reflection() -> None:
    anchors = np.array([[0.0, 0.0, 1.0], [4.0, 0.0, 1.02], [4.0, 4.0, 0.98], [0.0, 4.0, 1.0]])
    plane = plane_of(anchors)
    assert plane.normal[2] > 0.99 and plane.rms_m < 0.02
    p = np.array([[1.0, 2.0, 2.5]])
    mirrored = plane.reflect(p)
    assert mirrored[0, 2] == pytest.approx(2 * 1.0 - 2.5, abs=0.05)
    assert np.allclose(plane.reflect(mirrored), p)
    assert plane.side(p)[0] == pytest.approx(-plane.side(mirrored)[0])


def test_the_batch_mixture_finds_the_nlos_share_and_weighs_nlos_ranges_down() -> None:
    cfg = EstimatorConfig().nlos
    rng = np.random.default_rng(7)
    n = 4000
    nlos = rng.random(n) < 0.2
    r = rng.normal(0.0, 0.1, n) + nlos * rng.exponential(0.6, n)
    fit = fit_mixture(r, np.full(n, 0.1), np.zeros(n, dtype=int), np.arange(n) * 0.05, cfg)
    assert fit.share == pytest.approx(0.2, abs=0.04)
    assert fit.mean_excess_m == pytest.approx(0.6, rel=0.2)
    assert np.median(fit.weights[nlos & (r > 0.4)]) < 0.1 < 0.9 < np.median(fit.weights[~nlos])


def test_a_link_in_an_nlos_episode_raises_its_neighbours_prior_share() -> None:
    cfg = EstimatorConfig().nlos
    t = np.arange(800) * 0.1  # 80 s; link 1 is NLOS from 20 to 60 s (a window is +-10 s)
    link = np.array([0, 1] * 400)
    p_nlos = np.where((link == 1) & (t > 20.0) & (t < 60.0), 0.9, 0.02)
    share = link_shares(p_nlos, link, t, 0.05, cfg)
    episode = (link == 1) & (t > 30.0) & (t < 50.0)
    assert share[episode].min() > 0.5
    assert share[link == 0].max() < 0.1


def _drone(**kw: object) -> tuple[list, list, dict]:
    run = simulate_drone(DroneScenario(**kw))  # type: ignore[arg-type]
    return run.records, run.truth, run.delays_m


def test_a_drone_over_anchors_in_one_plane_gets_its_height_and_their_delays() -> None:
    """Gaussian noise, four anchors at 0.2 m each 0.16-0.35 m long, the room as a region: the
    mirror below the floor is ruled out by the region, the delays are estimated, heights hold
    to well under the 1 m the round-by-round tracker was off, and nothing is below the floor."""
    records, truth, delays = _drone(seed=5, duration_s=40.0, radio="typical+gaussian")
    counts: Counter[str] = Counter()
    rest, results = smooth_anchored(records, EstimatorConfig(), counts)
    assert not any(isinstance(r, Range) for r in rest)
    (result,) = results
    err, dz, below, inside = _scores(result.estimates, truth)
    assert np.median(err) < 0.3 and abs(np.median(dz)) < 0.3
    assert not below.any()
    assert inside.mean() > 0.9
    status = result.status
    assert status.mirror is not None and status.mirror["decided_by"] == "region"
    assert not status.ambiguous
    links = status.calibration["range_bias"]["links"]  # type: ignore[index]
    for anchor, delay in delays.items():
        assert links[f"drone-{anchor}"]["bias_m"] == pytest.approx(delay, abs=0.15)


def test_without_a_region_the_mirror_stays_open_and_the_covariance_holds_it() -> None:
    records, truth, _ = _drone(seed=5, duration_s=40.0, radio="typical+gaussian", region=False)
    _, (result,) = smooth_anchored(records, EstimatorConfig(), Counter())
    assert result.status.ambiguous
    assert result.status.mirror is not None and result.status.mirror["decided_by"] is None
    _, _, _, inside = _scores(result.estimates, truth)
    assert inside.mean() > 0.9  # the truth is on one side or the other: the ellipsoid holds both
    cov = np.asarray(result.estimates[len(result.estimates) // 2].cov).reshape(3, 3)
    assert np.sqrt(cov[2, 2]) > 0.5  # the height is not reported as known


def test_anchors_on_a_line_give_no_confident_estimate() -> None:
    records, truth, _ = _drone(seed=6, duration_s=30.0, layout="line", radio="typical+gaussian")
    _, (result,) = smooth_anchored(records, EstimatorConfig(), Counter())
    err, _, _, _ = _scores(result.estimates, truth)
    confident_and_wrong = []
    for e, d in zip(result.estimates, err, strict=False):
        if e.cov is None:
            continue
        sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(e.cov).reshape(3, 3)))))
        confident_and_wrong.append(d > 3 * sigma)
    assert len(confident_and_wrong) == len(err) and np.mean(confident_and_wrong) < 0.1


def test_a_node_standing_still_goes_back_to_the_round_by_round_smoother() -> None:
    """Standing still, each link's ranges give one distance, and a bias per link trades off
    against the position freely: no bias is determined, and the node is smoothed round by
    round as before (its ranges returned, the reason counted)."""
    from tests.test_refine import _log_with_nlos_bursts

    records = _log_with_nlos_bursts()
    counts: Counter[str] = Counter()
    rest, results = smooth_anchored(records, EstimatorConfig(), counts)
    assert results == [] and len(rest) == len(records)
    assert counts["anchors only, no bias determined (still?): smoothed round by round"] == 1
