"""A Gauss-Markov velocity (`motion.velocity_tau_s`): as a zero-velocity pull per keyframe
(1 / (sigma_v^2 tau) per second whatever the keyframe rate, indoor nodes only) or as the exact
integrated Ornstein-Uhlenbeck motion prior (factors.ou_motion)."""

from collections.abc import Callable

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import P, V
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors import (
    motion_prior_covariance,
    ou_motion_covariance,
    ou_motion_factor,
    ou_motion_residual,
)
from fgloc.core.config import MotionConfig
from fgloc.estimator.chains import MotionModel


def test_off_when_asked() -> None:
    m = MotionModel.of_node(MotionConfig(velocity_tau_s=0.0), "n1")
    assert m.velocity_prior_sigma(0.2) is None


def test_the_pull_per_second_does_not_depend_on_the_keyframe_rate() -> None:
    m = MotionModel.of_node(MotionConfig(velocity_tau_s=3.0, velocity_sigma_mps=1.0), "n1")
    for dt in (0.05, 0.2, 1.0):
        sigma = m.velocity_prior_sigma(dt)
        assert sigma is not None
        # information per keyframe over the keyframes in one second
        assert np.isclose((1.0 / dt) / sigma**2, 1.0 / 3.0)


def test_nodes_with_fixes_keep_their_velocity() -> None:
    m = MotionModel.of_node(MotionConfig(velocity_tau_s=3.0), "uav", has_fixes=True)
    assert m.velocity_prior_sigma(0.2) is None


def _jac(func: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    return numericalDerivative11(func, x, 1e-6)


def test_ou_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(3)
    p1, v1, p2, v2 = (rng.normal(0.0, 3.0, 3) for _ in range(4))
    dt, tau = 0.37, 3.0
    _, H_p1, H_v1, H_p2, H_v2 = ou_motion_residual(p1, v1, p2, v2, dt, tau)
    for H, f, x in (
        (H_p1, lambda x: ou_motion_residual(x, v1, p2, v2, dt, tau)[0], p1),
        (H_v1, lambda x: ou_motion_residual(p1, x, p2, v2, dt, tau)[0], v1),
        (H_p2, lambda x: ou_motion_residual(p1, v1, x, v2, dt, tau)[0], p2),
        (H_v2, lambda x: ou_motion_residual(p1, v1, p2, x, dt, tau)[0], v2),
    ):
        np.testing.assert_allclose(H, _jac(f, x), atol=1e-7)


def test_ou_tends_to_white_noise_acceleration_for_a_long_time_constant() -> None:
    q = np.array([0.8, 0.5, 0.01])
    wnoa = motion_prior_covariance(q, 0.4)
    np.testing.assert_allclose(ou_motion_covariance(q, 0.4, 1e4), wnoa, rtol=1e-3)


def test_ou_factor_cost_is_the_gaussian_one() -> None:
    rng = np.random.default_rng(5)
    q, t1, t2, tau = np.array([0.67, 0.67, 1e-3]), 10.0, 10.3, 3.0
    factor = ou_motion_factor(P(1), V(1), t1, P(2), V(2), t2, q, tau)
    x = [rng.normal(0.0, 1.0, 3) for _ in range(4)]
    values = gtsam.Values()
    for key, xi in zip((P(1), V(1), P(2), V(2)), x, strict=True):
        values.insert(key, xi)
    e, *_ = ou_motion_residual(x[0], x[1], x[2], x[3], t2 - t1, tau)
    cov = ou_motion_covariance(q, t2 - t1, tau)
    assert factor.error(values) == pytest.approx(0.5 * e @ np.linalg.solve(cov, e), rel=1e-9)
    with pytest.raises(ValueError):
        ou_motion_factor(P(1), V(1), t1, P(2), V(2), t1, q, tau)


def test_exact_mode_has_a_noise_that_does_not_grow_with_speed() -> None:
    cfg = MotionConfig(velocity_tau_s=3.0, velocity_sigma_mps=1.0, velocity_decay="exact")
    m = MotionModel.of_node(cfg, "n1")
    assert m.tau_s == 3.0 and m.velocity_prior_sigma(0.2) is None
    np.testing.assert_allclose(m.q(0.0, False), m.q(2.0, False))
    assert np.isclose(m.q(0.0, False)[0], 2.0 / 3.0)  # stationary variance q tau / 2 = 1
