"""Integrated Ornstein-Uhlenbeck (Gauss-Markov velocity) motion prior between keyframes.

The velocity decays to zero with time constant `tau` and is driven by white noise of power
spectral density `q` (per world axis, m^2/s^3), so its stationary variance is q tau / 2.
Between keyframes (p1, v1) at t1 and (p2, v2) at t2 = t1 + dt, with a = exp(-dt / tau):

    e = [p2 - p1 - tau (1 - a) v1 ;  v2 - a v1]                         [m ; m/s]
    Cov(e) = Q dt-blocks below (tends to the white-noise-acceleration one as tau -> inf)

The model is linear, so a JacobianFactor (in a LinearContainerFactor, linearised at zero) is
exact and native: no Python on the solver's hot path.
"""

from __future__ import annotations

import gtsam
import numpy as np


def _a_c(dt_s: float, tau_s: float) -> tuple[float, float]:
    a = float(np.exp(-dt_s / tau_s))
    return a, float(-tau_s * np.expm1(-dt_s / tau_s))  # tau (1 - a), exact for small dt


def ou_motion_residual(
    world_p1: np.ndarray,
    world_v1: np.ndarray,
    world_p2: np.ndarray,
    world_v2: np.ndarray,
    dt_s: float,
    tau_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual (6,) and its Jacobians (6x3 each) w.r.t. p1, v1, p2, v2."""
    a, c = _a_c(dt_s, tau_s)
    eye, zero = np.eye(3), np.zeros((3, 3))
    residual = np.concatenate([world_p2 - world_p1 - c * world_v1, world_v2 - a * world_v1])
    return (
        residual,
        np.vstack([-eye, zero]),
        np.vstack([-c * eye, -a * eye]),
        np.vstack([eye, zero]),
        np.vstack([zero, eye]),
    )


def ou_motion_covariance(q_m2_s3: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """The 6x6 covariance of the residual over an interval of `dt_s` seconds."""
    _, c = _a_c(dt_s, tau_s)
    b = 1.0 / tau_s
    one_a2 = -np.expm1(-2.0 * dt_s / tau_s)  # 1 - a^2
    vv = one_a2 / (2.0 * b)
    pv = c**2 / 2.0
    pp = (dt_s - 2.0 * c + one_a2 / (2.0 * b)) / b**2
    Q = np.diag(np.asarray(q_m2_s3, dtype=float))
    return np.block([[pp * Q, pv * Q], [pv * Q, vv * Q]])


def ou_motion_factor(
    key_p1: int,
    key_v1: int,
    t1_s: float,
    key_p2: int,
    key_v2: int,
    t2_s: float,
    q_m2_s3: np.ndarray,
    tau_s: float,
) -> gtsam.NonlinearFactor:
    """The exact linear factor of this model; needs t2 > t1 and tau > 0."""
    if not t2_s > t1_s or not tau_s > 0:
        raise ValueError(f"keyframe times must increase ({t1_s} -> {t2_s}), tau > 0 ({tau_s})")
    dt = t2_s - t1_s
    zero3 = np.zeros(3)
    _, H_p1, H_v1, H_p2, H_v2 = ou_motion_residual(zero3, zero3, zero3, zero3, dt, tau_s)
    cov = ou_motion_covariance(q_m2_s3, dt, tau_s)
    # the cost's information 0.5 x^T H^T C^-1 H x over the four keys, as a sum of Hessian
    # factors of at most three keys each (what the Python wrapper constructs), then one
    J = np.hstack([H_p1, H_v1, H_p2, H_v2])
    info = J.T @ np.linalg.solve(cov, J)
    keys = (key_p1, key_v1, key_p2, key_v2)

    def block(i: int, j: int) -> np.ndarray:
        return info[3 * i : 3 * i + 3, 3 * j : 3 * j + 3]

    g0 = np.zeros(3)
    parts = gtsam.GaussianFactorGraph()
    parts.push_back(
        gtsam.HessianFactor(
            *keys[:3],
            block(0, 0),
            block(0, 1),
            block(0, 2),
            g0,
            block(1, 1),
            block(1, 2),
            g0,
            block(2, 2),
            g0,
            0.0,
        )
    )
    parts.push_back(gtsam.HessianFactor(keys[3], block(3, 3), g0, 0.0))
    for i in range(3):  # the last key's couplings, each with no diagonal of its own
        zero = np.zeros((3, 3))
        parts.push_back(gtsam.HessianFactor(keys[i], keys[3], zero, block(i, 3), g0, zero, g0, 0.0))
    at_zero = gtsam.Values()
    for key in keys:
        at_zero.insert(key, zero3)
    return gtsam.LinearContainerFactor(gtsam.HessianFactor(parts), at_zero)
