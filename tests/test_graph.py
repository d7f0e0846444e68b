"""The graph builder: where measurements attach, and that its graphs solve to the truth."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgloc.core.config import load_config
from fgloc.estimator.chains import MotionModel
from fgloc.estimator.delta import AddResult
from fgloc.estimator.graph import GraphBuilder

STILL = MotionModel.constant(1e-4, 1e-4)


def _builder(**overrides: object) -> GraphBuilder:
    builder = GraphBuilder(load_config(**overrides))
    for i, xyz in enumerate([(0, 0, 0), (20, 0, 1), (20, 20, 2), (0, 20, 3)]):
        builder.add_anchor(f"a{i}", np.array(xyz, float), None)
    return builder


def _start(builder: GraphBuilder, node: str = "n", t: float = 0.0) -> None:
    builder.start_chain(node, t, np.array([8.0, 9.0, 1.5]), np.zeros(3), np.eye(3), 1.0, STILL)


def test_a_later_measurement_opens_a_keyframe_at_its_own_time() -> None:
    builder = _builder()
    _start(builder)
    assert builder.add_range(1.0, "n", "a0", 12.0, 0.1) == AddResult.ADDED
    assert [kf.t for kf in builder.chains["n"].keyframes] == [0.0, 1.0]
    assert isinstance(
        builder.delta.factors.at(builder.delta.factors.size() - 1), gtsam.RangeFactor3
    )


def test_a_measurement_just_after_the_newest_keyframe_waits_then_interpolates() -> None:
    builder = _builder()
    _start(builder)
    assert builder.add_range(0.05, "n", "a1", 14.0, 0.1) == AddResult.DEFERRED
    builder.add_range(1.0, "n", "a0", 12.0, 0.1)
    counts = builder.flush_deferred(now=1.0)
    assert counts[AddResult.ADDED] == 1 and not builder.deferred
    last = builder.delta.factors.at(builder.delta.factors.size() - 1)
    assert isinstance(last, gtsam.WnoaInterpFactorPoint3)


def test_a_waiting_measurement_gets_its_own_keyframe_after_the_deadline() -> None:
    builder = _builder()
    _start(builder)
    builder.add_range(0.1, "n", "a1", 14.0, 0.1)
    builder.flush_deferred(now=0.2)
    assert builder.deferred  # still within defer_max_s
    builder.flush_deferred(now=2.0)
    assert not builder.deferred
    assert [kf.t for kf in builder.chains["n"].keyframes] == [0.0, 0.1]


def test_a_measurement_older_than_every_keyframe_is_too_old() -> None:
    builder = _builder()
    _start(builder, t=5.0)
    assert builder.add_range(4.0, "n", "a0", 12.0, 0.1) == AddResult.TOO_OLD


def test_fixes_go_through_a_bias_state_that_random_walks() -> None:
    builder = _builder()
    _start(builder)
    for t in (0.0, 0.5, 1.2, 2.5):
        builder.add_fix(t, "n", np.array([8.0, 9.0, 1.5]), np.full(3, 2.5))
    assert len(builder.biases["n"].steps) == 3  # one state per started second


def test_a_gauss_markov_fix_bias_stays_near_its_sigma_where_a_random_walk_grows() -> None:
    """Ten minutes of bias states with no fix to pin them: the Gauss-Markov bias's marginal
    sigma is its stationary one (the fix's sigma); the random walk's grows as sqrt(t)."""

    def last_sigma(tau_s: float) -> float:
        builder = _builder(**{"fix": {"bias_tau_s": tau_s, "bias_walk_m_sqrt_s": 0.3}})
        sigma = np.full(3, 2.0)
        for t in np.arange(0.0, 600.0, 1.0):
            builder.fix_biases.key("n", float(t), sigma, builder.delta)
        graph, values = builder.delta.factors, builder.delta.values
        key = builder.biases["n"].steps[-1][1]
        marginals = gtsam.Marginals(graph, values)
        return float(np.sqrt(marginals.marginalCovariance(key)[0, 0]))

    assert last_sigma(30.0) == pytest.approx(2.0, rel=1e-3)
    assert last_sigma(0.0) == pytest.approx(np.hypot(2.0, 0.3 * np.sqrt(599.0)), rel=1e-3)


def test_interpolated_range_matches_the_constant_velocity_model() -> None:
    """Between two keyframes consistent with a constant velocity, the interpolated range
    factor has exactly the error of the range to the CV-extrapolated point."""
    builder = _builder()
    v = np.array([1.0, 0.5, 0.0])
    builder.start_chain("n", 0.0, np.array([5.0, 5.0, 1.5]), v, np.eye(3), 1.0, STILL)
    builder.add_altitude(1.0, "n", 1.5, 0.3)  # opens the keyframe at t = 1
    kf1 = builder.chains["n"].keyframes[1]
    kf1.p, kf1.v = np.array([5.0, 5.0, 1.5]) + v, v
    builder.delta.values.update(kf1.key_p, kf1.p)
    builder.delta.values.update(kf1.key_v, kf1.v)
    builder.add_range(0.4, "n", "a0", 5.0, 0.1)
    factor = builder.delta.factors.at(builder.delta.factors.size() - 1)
    p_at = np.array([5.0, 5.0, 1.5]) + 0.4 * v
    expected = np.linalg.norm(p_at) - 5.0
    assert factor.unwhitenedError(builder.delta.values)[0] == pytest.approx(expected, abs=1e-9)


def test_a_static_node_solves_to_its_position() -> None:
    builder = _builder()
    truth = np.array([7.0, 12.0, 1.5])
    rng = np.random.default_rng(0)
    builder.start_chain("n", 0.0, truth + [3.0, -2.0, 0.0], np.zeros(3), 25 * np.eye(3), 1.0, STILL)
    for t in np.arange(0.2, 6.0, 0.2):
        for i in range(4):
            a = builder.anchors[f"a{i}"][1]
            builder.add_range(
                float(t), "n", f"a{i}", float(np.linalg.norm(truth - a) + rng.normal(0, 0.05)), 0.05
            )
    delta = builder.take(6.0)
    result = gtsam.LevenbergMarquardtOptimizer(delta.factors, delta.values).optimize()
    newest = builder.chains["n"].newest
    error = result.atPoint3(newest.key_p) - truth
    assert np.linalg.norm(error[:2]) < 0.1  # anchors near the node's height: z is weaker
    assert abs(error[2]) < 0.5
