"""Time difference of arrival at a tag, in metres (PnPLoc): how much farther anchor b is from
the tag than anchor a, at the moment the tag heard them.

    e = (|p_b - p_tag| - |p_a - p_tag|) - tdoa_measured                  [m]

The three ends are positions at the measurement's time (the builder interpolates a moving
tag's state there). GTSAM has no native factor of this form: it is a CustomFactor over three
Point3 keys, small enough for the per-tag graphs PnPLoc needs.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

NORM_EPS_M = 1e-9


def tdoa_residual(
    world_p_tag: np.ndarray, world_p_a: np.ndarray, world_p_b: np.ndarray, tdoa_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual (1,) and its Jacobians (1x3 each) w.r.t. p_tag, p_a, p_b."""
    to_a, to_b = world_p_a - world_p_tag, world_p_b - world_p_tag
    dist_a = float(np.sqrt(to_a @ to_a + NORM_EPS_M**2))
    dist_b = float(np.sqrt(to_b @ to_b + NORM_EPS_M**2))
    unit_a, unit_b = (to_a / dist_a).reshape(1, 3), (to_b / dist_b).reshape(1, 3)
    residual = np.array([dist_b - dist_a - tdoa_m])
    return residual, unit_a - unit_b, -unit_a, unit_b


def _error(
    tdoa_m: float,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[np.ndarray] | None,
) -> np.ndarray:
    key_tag, key_a, key_b = this.keys()
    residual, H_tag, H_a, H_b = tdoa_residual(
        values.atPoint3(key_tag), values.atPoint3(key_a), values.atPoint3(key_b), tdoa_m
    )
    if jacobians is not None:
        jacobians[0], jacobians[1], jacobians[2] = H_tag, H_a, H_b
    return residual


def tdoa_factor(
    key_tag: int, key_a: int, key_b: int, tdoa_m: float, noise: gtsam.noiseModel.Base
) -> gtsam.NonlinearFactor:
    """A CustomFactor over the tag's and the two anchors' positions."""
    return gtsam.CustomFactor(noise, [key_tag, key_a, key_b], partial(_error, tdoa_m))
