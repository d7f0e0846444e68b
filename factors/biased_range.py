"""Range between two points with a common additive bias, the measured range's own offset
(an antenna delay, a persisting excess shared by every pair it is estimated over):

    e = |p_a - p_b| + b - range_measured          [m]

GTSAM's native `RangeFactorWithTransformBias3D` takes a Pose3 first end; between two Point3
there is none, so this is a CustomFactor over (p_a, p_b, b), b a scalar (double) value. It is
meant for small graphs (the anchors' survey), not a hot path.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

NORM_EPS_M = 1e-9


def biased_range_residual(
    world_p_a: np.ndarray, world_p_b: np.ndarray, bias_m: float, range_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual (1,) and its Jacobians w.r.t. p_a (1x3), p_b (1x3) and b (1x1)."""
    diff = np.asarray(world_p_a, dtype=float) - np.asarray(world_p_b, dtype=float)
    dist = float(np.sqrt(diff @ diff + NORM_EPS_M**2))
    unit = (diff / dist).reshape(1, 3)
    return np.array([dist + bias_m - range_m]), unit, -unit, np.ones((1, 1))


def _error(
    range_m: float,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[np.ndarray] | None,
) -> np.ndarray:
    keys = this.keys()
    residual, h_a, h_b, h_bias = biased_range_residual(
        values.atPoint3(keys[0]), values.atPoint3(keys[1]), values.atDouble(keys[2]), range_m
    )
    if jacobians is not None:
        jacobians[0], jacobians[1], jacobians[2] = h_a, h_b, h_bias
    return residual


def biased_range_factor(
    key_a: int, key_b: int, key_bias: int, range_m: float, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """The factor of one range between points `key_a` and `key_b` with bias `key_bias`."""
    return gtsam.CustomFactor(noise, [key_a, key_b, key_bias], partial(_error, float(range_m)))
