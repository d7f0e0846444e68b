"""Height observation of a CV state: a known floor, a barometer, a floor-finding manoeuvre.

    e = (p + v dt)_z - z_measured                                        [m]

At dt = 0 the builder uses GTSAM's native PriorFactorPoint3 with zero precision on x and y,
which has exactly this error and Jacobian.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

UNIT_Z = np.array([[0.0, 0.0, 1.0]])


def altitude_residual(
    world_p: np.ndarray, world_v: np.ndarray, dt_s: float, z_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual (1,) and its Jacobians (1x3) w.r.t. p and v."""
    residual = np.array([world_p[2] + dt_s * world_v[2] - z_m])
    return residual, UNIT_Z.copy(), dt_s * UNIT_Z


def _error(
    z_m: float,
    dt_s: float,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[np.ndarray] | None,
) -> np.ndarray:
    key_p, key_v = this.keys()
    residual, H_p, H_v = altitude_residual(
        values.atPoint3(key_p), values.atPoint3(key_v), dt_s, z_m
    )
    if jacobians is not None:
        jacobians[0], jacobians[1] = H_p, H_v
    return residual


def altitude_factor(
    key_p: int, key_v: int | None, dt_s: float, z_m: float, sigma_m: float
) -> gtsam.NonlinearFactor:
    """Native z-only prior at dt = 0, else a CustomFactor over (p, v)."""
    if dt_s == 0.0 or key_v is None:
        noise = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, sigma_m**-2]))
        return gtsam.PriorFactorPoint3(key_p, np.array([0.0, 0.0, z_m]), noise)
    noise_1d = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
    return gtsam.CustomFactor(noise_1d, [key_p, key_v], partial(_error, z_m, dt_s))
