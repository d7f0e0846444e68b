"""Noise models: Gaussian sigmas wrapped in a robust M-estimator for NLOS bias and outliers."""

from __future__ import annotations

from enum import StrEnum

import gtsam
import numpy as np


class RobustKernel(StrEnum):
    """The M-estimators fgloc offers for range-like measurements."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"
    TUKEY = "tukey"
    DCS = "dcs"


_ESTIMATORS = {
    RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber.Create,
    RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy.Create,
    RobustKernel.TUKEY: gtsam.noiseModel.mEstimator.Tukey.Create,
    RobustKernel.DCS: gtsam.noiseModel.mEstimator.DCS.Create,
}


def robust_noise(
    sigmas: float | np.ndarray, kernel: RobustKernel, k: float, dim: int = 1
) -> gtsam.noiseModel.Base:
    """A diagonal Gaussian of `sigmas` (one per row), robustified by `kernel` at `k` sigmas."""
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), (dim,)).copy()
    base = gtsam.noiseModel.Diagonal.Sigmas(sig)
    if kernel == RobustKernel.NONE:
        return base
    return gtsam.noiseModel.Robust.Create(_ESTIMATORS[kernel](k), base)


def kernel_weight(kernel: RobustKernel, residual_m: float, sigma_m: float, k: float) -> float:
    """The weight `kernel` at `k` sigmas gives a residual (what `robust_noise` applies to it
    at the solution): 1 without a kernel."""
    if kernel == RobustKernel.NONE:
        return 1.0
    return float(_ESTIMATORS[kernel](k).weight(residual_m / sigma_m))  # type: ignore[attr-defined]


def huber_weight(residual_m: float, sigma_m: float, k: float) -> float:
    """The Huber weight of a residual, for factors that cannot hold a kernel themselves:
    1 within `k` sigmas, falling as k sigma / |residual| beyond."""
    bound = k * sigma_m
    return 1.0 if abs(residual_m) <= bound else bound / abs(residual_m)


def huber_weights(z: np.ndarray, k: float | np.ndarray) -> np.ndarray:
    """`huber_weight` of many residuals at once, each already divided by its sigma (`k`:
    one width, or one per residual)."""
    a = np.abs(z)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def huber_cost(z: np.ndarray, k: float | np.ndarray) -> np.ndarray:
    """The Huber loss of residuals divided by their sigmas: z^2 / 2 within `k`, linear
    beyond (what a robust least-squares fit at width `k` minimises)."""
    a = np.abs(z)
    return np.where(a <= k, 0.5 * a**2, k * (a - 0.5 * k))


def asymmetric_huber_weight(residual_m: float, sigma_m: float, k: float, k_long: float) -> float:
    """A Huber weight whose kernel is narrower for ranges measured longer than predicted
    (`residual_m` > 0): NLOS excess and outliers only ever lengthen a range, so a long range
    is less likely to be noise than a short one by as much."""
    return huber_weight(residual_m, sigma_m, k_long if residual_m > 0 else k)
