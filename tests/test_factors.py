"""Every factor's residual Jacobians against numerical derivatives, and against the native
GTSAM factor that computes the same thing."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, P, V
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors import (
    RangeEnd,
    altitude_factor,
    altitude_residual,
    biased_range_factor,
    biased_range_residual,
    cv_range_factor,
    cv_range_residual,
    fix_factor,
    fix_residual,
    motion_prior_covariance,
    motion_prior_factor,
    motion_prior_residual,
)

RNG = np.random.default_rng(7)


def _vec() -> np.ndarray:
    return RNG.normal(0.0, 3.0, 3)


def _jacobian_of(func, x: np.ndarray) -> np.ndarray:
    return numericalDerivative11(func, x, 1e-6)


@pytest.mark.parametrize("dt_a,dt_b", [(0.0, 0.0), (0.13, 0.0), (-0.08, 0.21)])
def test_cv_range_jacobians_match_numerical(dt_a: float, dt_b: float) -> None:
    p_a, v_a, p_b, v_b = _vec(), _vec(), _vec(), _vec()
    r = 4.2
    _, H_pa, H_va, H_pb, H_vb = cv_range_residual(p_a, v_a, dt_a, p_b, v_b, dt_b, r)

    def res(**kw: np.ndarray) -> np.ndarray:
        args = {"p_a": p_a, "v_a": v_a, "p_b": p_b, "v_b": v_b} | kw
        return cv_range_residual(args["p_a"], args["v_a"], dt_a, args["p_b"], args["v_b"], dt_b, r)[
            0
        ]

    np.testing.assert_allclose(H_pa, _jacobian_of(lambda x: res(p_a=x), p_a), atol=1e-7)
    np.testing.assert_allclose(H_va, _jacobian_of(lambda x: res(v_a=x), v_a), atol=1e-7)
    np.testing.assert_allclose(H_pb, _jacobian_of(lambda x: res(p_b=x), p_b), atol=1e-7)
    np.testing.assert_allclose(H_vb, _jacobian_of(lambda x: res(v_b=x), v_b), atol=1e-7)


def test_cv_range_residual_is_distance_at_the_range_time() -> None:
    p_a, v_a = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    p_b = np.array([10.0, 0.0, 0.0])
    residual, *_ = cv_range_residual(p_a, v_a, 2.0, p_b, np.zeros(3), 0.0, 7.5)
    assert residual[0] == pytest.approx(8.0 - 7.5)


def _values(**points: np.ndarray) -> gtsam.Values:
    keys = {"pa": P(1), "va": V(1), "pb": P(2), "vb": V(2), "anchor": A(0)}
    values = gtsam.Values()
    for name, value in points.items():
        values.insert(keys[name], value)
    return values


def test_cv_range_custom_equals_native_range_factor_at_zero_offset() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    values = _values(pa=_vec(), va=_vec(), pb=_vec(), vb=_vec())
    end_a, end_b = RangeEnd(P(1), V(1), 0.0), RangeEnd(P(2), V(2), 0.0)
    native = cv_range_factor(end_a, end_b, 3.0, noise)
    custom = cv_range_factor(end_a, end_b, 3.0, noise, prefer_native=False)
    assert isinstance(native, gtsam.RangeFactor3)
    assert isinstance(custom, gtsam.CustomFactor)
    assert custom.error(values) == pytest.approx(native.error(values), rel=1e-9)
    A_native, b_native = native.linearize(values).jacobian()
    A_custom, b_custom = custom.linearize(values).jacobian()
    # custom column order: pa, va, pb, vb; native: pa, pb
    np.testing.assert_allclose(A_custom[:, 0:3], A_native[:, 0:3], atol=1e-9)
    np.testing.assert_allclose(A_custom[:, 6:9], A_native[:, 3:6], atol=1e-9)
    np.testing.assert_allclose(A_custom[:, [3, 4, 5, 9, 10, 11]], 0.0, atol=1e-12)
    np.testing.assert_allclose(b_custom, b_native, atol=1e-9)


def test_cv_range_equals_native_range_to_the_extrapolated_point() -> None:
    """A CV state ranged at t_k + dt is RangeFactor3 evaluated at p + v dt."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    p_a, v_a, anchor, dt = _vec(), _vec(), _vec(), 0.17
    custom = cv_range_factor(RangeEnd(P(1), V(1), dt), RangeEnd(A(0)), 5.0, noise)
    native = gtsam.RangeFactor3(P(1), A(0), 5.0, noise)
    moved = _values(pa=p_a + dt * v_a, anchor=anchor)
    assert custom.error(_values(pa=p_a, va=v_a, anchor=anchor)) == pytest.approx(
        native.error(moved), rel=1e-9
    )


def test_cv_range_to_a_known_point_has_only_the_state_keys() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    anchor = (3.0, 4.0, 0.0)
    factor = cv_range_factor(RangeEnd(P(1), V(1), 0.5), RangeEnd(world_p_known=anchor), 5.0, noise)
    values = _values(pa=np.zeros(3), va=np.zeros(3))
    assert list(factor.keys()) == [P(1), V(1)]
    assert factor.error(values) == pytest.approx(0.0, abs=1e-12)


def test_cv_range_between_two_known_points_is_refused() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    known = RangeEnd(world_p_known=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        cv_range_factor(known, known, 1.0, noise)


def test_motion_prior_jacobians_match_numerical() -> None:
    p1, v1, p2, v2, dt = _vec(), _vec(), _vec(), _vec(), 0.37
    _, H_p1, H_v1, H_p2, H_v2 = motion_prior_residual(p1, v1, p2, v2, dt)
    np.testing.assert_allclose(
        H_p1, _jacobian_of(lambda x: motion_prior_residual(x, v1, p2, v2, dt)[0], p1), atol=1e-7
    )
    np.testing.assert_allclose(
        H_v1, _jacobian_of(lambda x: motion_prior_residual(p1, x, p2, v2, dt)[0], v1), atol=1e-7
    )
    np.testing.assert_allclose(
        H_p2, _jacobian_of(lambda x: motion_prior_residual(p1, v1, x, v2, dt)[0], p2), atol=1e-7
    )
    np.testing.assert_allclose(
        H_v2, _jacobian_of(lambda x: motion_prior_residual(p1, v1, p2, x, dt)[0], v2), atol=1e-7
    )


def test_motion_prior_matches_native_wnoa_factor() -> None:
    q = np.array([0.8, 0.5, 0.01])
    t1, t2 = 10.0, 10.4
    factor = motion_prior_factor(P(1), V(1), t1, P(2), V(2), t2, q)
    p1, v1, p2, v2 = _vec(), _vec(), _vec(), _vec()
    residual, *_ = motion_prior_residual(p1, v1, p2, v2, t2 - t1)
    np.testing.assert_allclose(factor.evaluateError(p1, v1, p2, v2), residual, atol=1e-12)
    R = factor.noiseModel().R()
    np.testing.assert_allclose(
        np.linalg.inv(R.T @ R), motion_prior_covariance(q, t2 - t1), rtol=1e-9, atol=1e-15
    )
    values = _values(pa=p1, va=v1, pb=p2, vb=v2)
    cov = motion_prior_covariance(q, t2 - t1)
    assert factor.error(values) == pytest.approx(0.5 * residual @ np.linalg.solve(cov, residual))


def test_motion_prior_refuses_non_increasing_times() -> None:
    with pytest.raises(ValueError):
        motion_prior_factor(P(1), V(1), 2.0, P(2), V(2), 2.0, np.ones(3))


def test_fix_jacobians_and_native_prior() -> None:
    p, v, z, dt = _vec(), _vec(), _vec(), 0.25
    _, H_p, H_v = fix_residual(p, v, dt, z)
    np.testing.assert_allclose(H_p, _jacobian_of(lambda x: fix_residual(x, v, dt, z)[0], p))
    np.testing.assert_allclose(H_v, _jacobian_of(lambda x: fix_residual(p, x, dt, z)[0], v))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 2.5)
    custom = fix_factor(P(1), V(1), dt, z, noise)
    native = fix_factor(P(1), V(1), 0.0, z, noise)
    assert isinstance(native, gtsam.PriorFactorPoint3)
    assert custom.error(_values(pa=p, va=v)) == pytest.approx(
        native.error(_values(pa=p + dt * v)), rel=1e-9
    )


def test_altitude_jacobians_and_native_masked_prior() -> None:
    p, v, dt, z, sigma = _vec(), _vec(), 0.3, 1.7, 0.25
    _, H_p, H_v = altitude_residual(p, v, dt, z)
    np.testing.assert_allclose(H_p, _jacobian_of(lambda x: altitude_residual(x, v, dt, z)[0], p))
    np.testing.assert_allclose(H_v, _jacobian_of(lambda x: altitude_residual(p, x, dt, z)[0], v))
    native = altitude_factor(P(1), V(1), 0.0, z, sigma)
    custom = altitude_factor(P(1), V(1), dt, z, sigma)
    expected_native = 0.5 * ((p[2] - z) / sigma) ** 2
    assert native.error(_values(pa=p)) == pytest.approx(expected_native, rel=1e-9)
    expected_custom = 0.5 * ((p[2] + dt * v[2] - z) / sigma) ** 2
    assert custom.error(_values(pa=p, va=v)) == pytest.approx(expected_custom, rel=1e-9)
    A_native, _ = native.linearize(_values(pa=p)).jacobian()
    np.testing.assert_allclose(A_native[2], [0.0, 0.0, 1.0 / sigma])
    np.testing.assert_allclose(A_native[:2], 0.0)


def test_biased_range_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(3)
    p_a, p_b, bias, z = rng.normal(size=3), rng.normal(size=3) + 2.0, 0.3, 4.0
    _, h_a, h_b, h_bias = biased_range_residual(p_a, p_b, bias, z)
    num_a = numericalDerivative11(lambda x: biased_range_residual(x, p_b, bias, z)[0], p_a, 1e-6)
    num_b = numericalDerivative11(lambda x: biased_range_residual(p_a, x, bias, z)[0], p_b, 1e-6)
    num_bias = numericalDerivative11(
        lambda x: biased_range_residual(p_a, p_b, float(x[0]), z)[0], np.array([bias]), 1e-6
    )
    np.testing.assert_allclose(h_a, num_a, atol=1e-7)
    np.testing.assert_allclose(h_b, num_b, atol=1e-7)
    np.testing.assert_allclose(h_bias, num_bias, atol=1e-7)


def test_biased_range_factor_error_is_the_residual() -> None:
    values = gtsam.Values()
    values.insert(1, np.zeros(3))
    values.insert(2, np.array([3.0, 4.0, 0.0]))
    values.insert(3, 0.25)
    factor = biased_range_factor(1, 2, 3, 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1))
    np.testing.assert_allclose(factor.unwhitenedError(values), [0.25], atol=1e-12)
