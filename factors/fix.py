"""Absolute position observation (GPS, RTK, a camera that sees the node) of a CV state.

    e = (p + v dt) - z_measured                                          [m]

with dt = t_fix - t_keyframe. At dt = 0 this is GTSAM's native PriorFactorPoint3.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np


def fix_residual(
    world_p: np.ndarray, world_v: np.ndarray, dt_s: float, world_z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual (3,) and its Jacobians (3x3) w.r.t. p and v."""
    residual = world_p + dt_s * world_v - world_z
    return residual, np.eye(3), dt_s * np.eye(3)


def _error(
    world_z: np.ndarray,
    dt_s: float,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[np.ndarray] | None,
) -> np.ndarray:
    key_p, key_v = this.keys()
    residual, H_p, H_v = fix_residual(values.atPoint3(key_p), values.atPoint3(key_v), dt_s, world_z)
    if jacobians is not None:
        jacobians[0], jacobians[1] = H_p, H_v
    return residual


def fix_factor(
    key_p: int,
    key_v: int | None,
    dt_s: float,
    world_z: np.ndarray,
    noise: gtsam.noiseModel.Base,
) -> gtsam.NonlinearFactor:
    """Native PriorFactorPoint3 at dt = 0, else a CustomFactor over (p, v)."""
    world_z = np.asarray(world_z, dtype=float)
    if dt_s == 0.0 or key_v is None:
        return gtsam.PriorFactorPoint3(key_p, world_z, noise)
    return gtsam.CustomFactor(noise, [key_p, key_v], partial(_error, world_z, dt_s))
