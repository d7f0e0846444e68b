"""A node's height from the ranges of one vertical sweep (TrackIO §3.5), as a least-squares fit.

The UAV hovers and climbs through the floors and back down; a node keeps one height `z`
through the sweep (it stays on its floor) while it may walk. Seen from a hovering UAV a node
is its height and its horizontal distance rho(t) from the UAV, so each range is

    r_i = sqrt(rho(t_i)^2 + (c_z,i - z)^2) + e_i,

with `c_z,i` the UAV's height when it ranged. rho is one number for a node standing still,
or a track of knots `KNOT_S` apart joined by a white-noise-acceleration prior of spectral
density `q` (second differences of the knots have variance 2/3 q dt^3) for a walker. The
ranges' minimum as the UAV passes the node's plane fixes `z`; going up and coming down,
a walker's own approach shifts that minimum one way and then the other, so the two passes
together give its height. The UAV's horizontal estimate is not used: it hovers, and the
slow part of its estimate's error would only move rho.

Robustness: NLOS excess and outliers only lengthen ranges, so the fit is iteratively
re-weighted with a Huber kernel at `KERNEL_SHORT` sigmas for ranges measured shorter than
the fit and `KERNEL_LONG` for longer ones. Covariance: the Gauss-Newton inverse at the
solution, scaled by the residuals' variance factor (never below 1) and by their lag-one
correlation in time, (1 + rho) / (1 - rho): an NLOS episode lengthens many ranges at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from factors import huber_weights
from fgloc.estimator.initialize import Aperture

KNOT_S = 0.5
# a walker's distance track has at most this many knots (a sweep of ten minutes): its dense
# Jacobian grows with their square, and a longer "sweep" is a clock jump, not a hover
MAX_KNOTS = 1201
KERNEL_SHORT = 1.5
KERNEL_LONG = 0.75
IRLS_PASSES = 4
MAX_RHO = 0.9


# the ranges of one node in the sweep, as arrays: time, other end, range, sigma (an aperture's)
SweepRanges = Aperture


@dataclass(frozen=True)
class HeightFit:
    """The fitted height `z_m` with its sigma, the horizontal distance track (knot times,
    distances), the range residuals' chi-square per degree of freedom and the fit's cost
    (half the weighted squared residuals, prior included)."""

    z_m: float
    sigma_z_m: float
    knot_t_s: np.ndarray
    knot_rho_m: np.ndarray
    cost: float
    chi2_dof: float
    moving: bool
    n_ranges: int


class _Model:
    """Residuals and Jacobian of the fit. Standing still: parameters [z, rho]. Walking:
    [z, s2, g_0, g_1, ...], the squared distance g = rho^2 at knots `KNOT_S` apart, whose
    second differences are 2 s2 dt^2 (a straight walk at speed sqrt(s2)) up to acceleration
    noise of density `q` ((2 rho)^2 2/3 q dt^3 each), re-weighted by a Huber kernel so that
    the few knots where the walker turns may break the pattern."""

    def __init__(self, data: SweepRanges, knots: np.ndarray, q: float | None) -> None:
        self.data, self.knots, self.q = data, knots, q
        m = len(knots)
        self.moving = q is not None
        self.j, self.u = np.zeros(len(data), int), np.zeros(len(data))
        self.dt = 1.0
        if self.moving:
            self.dt = float(knots[1] - knots[0])
            j = np.clip(((data.t_s - knots[0]) // self.dt).astype(int), 0, m - 2)
            self.j, self.u = j, np.clip((data.t_s - knots[j]) / self.dt, 0.0, 1.0)
        self.weights = np.ones(len(data))
        self.prior_weights = np.ones(max(m - 2, 0))
        self.sigma_g = np.ones(max(m - 2, 0))

    def g(self, theta: np.ndarray) -> np.ndarray:
        """The squared horizontal distance at each range's time."""
        if not self.moving:
            return np.full(len(self.data), theta[1] ** 2)
        knots = theta[2:]
        return (1 - self.u) * knots[self.j] + self.u * knots[self.j + 1]

    def predicted(self, theta: np.ndarray) -> np.ndarray:
        dz = self.data.world_c[:, 2] - theta[0]
        return np.sqrt(np.maximum(self.g(theta), 0.0) + dz**2)

    def range_error(self, theta: np.ndarray) -> np.ndarray:
        """measured - predicted (m): positive where a range is longer than the fit."""
        return self.data.range_m - self.predicted(theta)

    def _prior(self, theta: np.ndarray) -> np.ndarray:
        k = theta[2:]
        return (k[2:] - 2 * k[1:-1] + k[:-2] - 2.0 * theta[1] * self.dt**2) / self.sigma_g

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        s = np.sqrt(self.weights) / self.data.sigma_m
        out = -self.range_error(theta) * s
        if self.moving and len(theta) > 4:
            return np.concatenate([out, np.sqrt(self.prior_weights) * self._prior(theta)])
        return out

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        d = np.maximum(self.predicted(theta), 1e-9)
        s = np.sqrt(self.weights) / self.data.sigma_m
        n = len(self.data)
        m = len(theta) - 2 if self.moving else 0
        jac = np.zeros((n + max(m - 2, 0), len(theta)))
        jac[:n, 0] = -(self.data.world_c[:, 2] - theta[0]) / d * s
        if not self.moving:
            jac[:n, 1] = theta[1] / d * s
            return jac
        dg = 0.5 / d * s
        idx = np.arange(n)
        np.add.at(jac, (idx, 2 + self.j), (1 - self.u) * dg)
        np.add.at(jac, (idx, 3 + self.j), self.u * dg)
        if m > 2:
            rows = n + np.arange(m - 2)
            w = np.sqrt(self.prior_weights) / self.sigma_g
            for off, coef in ((0, 1.0), (1, -2.0), (2, 1.0)):
                jac[rows, 2 + np.arange(m - 2) + off] = coef * w
            jac[rows, 1] = -2.0 * self.dt**2 * w
        return jac

    def reweigh(self, theta: np.ndarray) -> None:
        e = self.range_error(theta) / self.data.sigma_m
        k = np.where(e > 0, KERNEL_LONG, KERNEL_SHORT)
        self.weights = huber_weights(e, k)
        if self.moving and len(theta) > 4:
            self.set_prior_sigma(theta)
            p = np.abs(self._prior(theta))
            self.prior_weights = np.where(
                p <= KERNEL_SHORT, 1.0, KERNEL_SHORT / np.maximum(p, 1e-12)
            )

    def set_prior_sigma(self, theta: np.ndarray) -> None:
        rho = np.sqrt(np.maximum(theta[3:-1], 1.0))
        assert self.q is not None
        self.sigma_g = 2.0 * rho * np.sqrt(2.0 / 3.0 * self.q * self.dt**3)


def fit_height(data: SweepRanges, start_z_m: float, q_move: float | None) -> HeightFit | None:
    """Fit the node's height from `start_z_m` and its distance track; `q_move` None fits a
    node standing still. None when the ranges cannot carry the fit (fewer than four, a
    singular solution, or a walker's ranges spread over more than `MAX_KNOTS` knots)."""
    if len(data) < 4:
        return None
    dz = data.world_c[:, 2] - start_z_m
    g0 = np.maximum(data.range_m**2 - dz**2, 1.0)
    if q_move is None:
        knots = np.array([float(np.mean(data.t_s))])
        theta = np.array([start_z_m, float(np.sqrt(np.median(g0)))])
    else:
        t_lo, t_hi = float(data.t_s.min()), float(data.t_s.max())
        if not (t_hi - t_lo) / KNOT_S < MAX_KNOTS - 1:
            return None
        knots = t_lo + KNOT_S * np.arange(int(np.ceil((t_hi - t_lo) / KNOT_S)) + 1)
        g_knots = np.interp(knots, data.t_s, g0)
        theta = np.concatenate([[start_z_m, 1.0], g_knots])
    model = _Model(data, knots, q_move)
    if model.moving:
        model.set_prior_sigma(theta)
    for _ in range(IRLS_PASSES):
        sol = least_squares(model.residuals, theta, jac=model.jacobian, method="lm")
        theta = sol.x
        model.reweigh(theta)
    return _summary(model, theta, knots)


def _summary(model: _Model, theta: np.ndarray, knots: np.ndarray) -> HeightFit | None:
    jac = model.jacobian(theta)
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    e = model.range_error(theta) / model.data.sigma_m
    chi2 = float(np.sum(model.weights * e**2))
    dof = max(len(e) - 2.0, 1.0)
    factor = max(1.0, chi2 / dof) * correlation_factor(e, model.data.t_s)
    if not np.isfinite(cov[0, 0]) or cov[0, 0] <= 0:
        return None
    cost = 0.5 * float(np.sum(model.residuals(theta) ** 2))
    rho = np.sqrt(np.maximum(theta[2:], 0.0)) if model.moving else theta[1:2].copy()
    return HeightFit(
        float(theta[0]),
        float(np.sqrt(cov[0, 0] * factor)),
        knots,
        rho,
        cost,
        chi2 / dof,
        model.moving,
        len(e),
    )


def correlation_factor(e: np.ndarray, t_s: np.ndarray) -> float:
    """(1 + rho) / (1 - rho) of the residuals' lag-one correlation in time (clipped at the
    long kernel's bound: an outlier is not a trend)."""
    if len(e) < 10:
        return 1.0
    z = np.clip(e[np.argsort(t_s)], -3.0, 3.0)
    z = z - z.mean()
    denom = float(np.sum(z * z))
    if denom <= 0:
        return 1.0
    rho = min(max(float(np.sum(z[1:] * z[:-1]) / denom), 0.0), MAX_RHO)
    return (1 + rho) / (1 - rho)
