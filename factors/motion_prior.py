"""Constant-velocity motion prior between a node's consecutive keyframes.

The node's acceleration is white noise with power spectral density `q` (per world axis,
in m^2/s^3). Between keyframes (p1, v1) at t1 and (p2, v2) at t2 = t1 + dt:

    e = [p2 - p1 - v1 dt ;  v2 - v1]                                    [m ; m/s]
    Cov(e) = [[dt^3/3 Q, dt^2/2 Q], [dt^2/2 Q, dt Q]],   Q = diag(q)

A walker with sharp turns needs q of order 1 m^2/s^3 horizontally; a static node 1e-3.
GTSAM's WnoaMotionFactorPoint3 is this model natively and the builder returns it.
"""

from __future__ import annotations

import gtsam
import numpy as np


def motion_prior_residual(
    world_p1: np.ndarray,
    world_v1: np.ndarray,
    world_p2: np.ndarray,
    world_v2: np.ndarray,
    dt_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual (6,) and its Jacobians (6x3 each) w.r.t. p1, v1, p2, v2."""
    eye, zero = np.eye(3), np.zeros((3, 3))
    residual = np.concatenate([world_p2 - world_p1 - dt_s * world_v1, world_v2 - world_v1])
    H_p1 = np.vstack([-eye, zero])
    H_v1 = np.vstack([-dt_s * eye, -eye])
    H_p2 = np.vstack([eye, zero])
    H_v2 = np.vstack([zero, eye])
    return residual, H_p1, H_v1, H_p2, H_v2


def motion_prior_covariance(q_m2_s3: np.ndarray, dt_s: float) -> np.ndarray:
    """The 6x6 covariance of the residual over an interval of `dt_s` seconds."""
    Q = np.diag(np.asarray(q_m2_s3, dtype=float))
    return np.block([[dt_s**3 / 3 * Q, dt_s**2 / 2 * Q], [dt_s**2 / 2 * Q, dt_s * Q]])


def motion_prior_factor(
    key_p1: int,
    key_v1: int,
    t1_s: float,
    key_p2: int,
    key_v2: int,
    t2_s: float,
    q_m2_s3: np.ndarray,
) -> gtsam.NonlinearFactor:
    """The native GTSAM factor of this model (WnoaMotionFactorPoint3); needs t2 > t1."""
    if not t2_s > t1_s:
        raise ValueError(f"keyframe times must increase ({t1_s} -> {t2_s})")
    return gtsam.WnoaMotionFactorPoint3(
        gtsam.StateData(key_p1, key_v1, t1_s),
        gtsam.StateData(key_p2, key_v2, t2_s),
        np.asarray(q_m2_s3, dtype=float),
    )
