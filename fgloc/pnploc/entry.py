"""Where a tag that hears only TDoAs is: the static least-squares point of its buffered TDoAs
(the paper's per-epoch Levenberg-Marquardt, here over an aperture), for it to enter the
graph. Accepted when its residuals pass a chi-square test; its covariance is the fit's."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

CHI2_P = 0.999  # a fit this unlikely is not the tag's (an NLOS excess, a moved anchor)


@dataclass(frozen=True)
class TdoaFix:
    world_p: np.ndarray
    cov_p: np.ndarray
    chi2: float
    dof: int
    # another point that fits too (anchors near one plane mirror the tag through it): the
    # fit is not the tag's until a height or another anchor decides
    runner_up_p: np.ndarray | None = None

    @property
    def ambiguous(self) -> bool:
        return self.runner_up_p is not None


def _residuals(
    p: np.ndarray, world_a: np.ndarray, world_b: np.ndarray, tdoa_m: np.ndarray
) -> np.ndarray:
    return np.linalg.norm(world_b - p, axis=1) - np.linalg.norm(world_a - p, axis=1) - tdoa_m


def solve_tdoa_position(
    world_a: np.ndarray,
    world_b: np.ndarray,
    tdoa_m: np.ndarray,
    sigma_m: np.ndarray,
    z_fixed_m: float | None = None,
) -> TdoaFix | None:
    """The point (n x 3 anchor ends, n TDoAs in metres with their sigmas) that fits best,
    from starts spread over the anchors' box; None when too few anchors determine it or no
    start fits (chi-square, p = 0.999). With `z_fixed_m` the height is not estimated."""
    anchors = np.unique(np.vstack([world_a, world_b]), axis=0)
    free = 2 if z_fixed_m is not None else 3
    if _independent(world_a, world_b) <= free:
        return None  # no more independent TDoAs than unknowns: nothing tests the fit
    lo, hi = anchors.min(axis=0), anchors.max(axis=0)
    z0 = z_fixed_m if z_fixed_m is not None else float(anchors[:, 2].mean())

    def full(x: np.ndarray) -> np.ndarray:
        return np.array([x[0], x[1], z0]) if free == 2 else x

    def weighted(x: np.ndarray) -> np.ndarray:
        return _residuals(full(x), world_a, world_b, tdoa_m) / sigma_m

    fits = []
    for fx in (0.25, 0.5, 0.75):
        for fy in (0.25, 0.5, 0.75):
            for dz in (-1.0, 1.0) if free == 3 else (0.0,):  # below and above the anchors
                start = np.array(
                    [lo[0] + fx * (hi[0] - lo[0]), lo[1] + fy * (hi[1] - lo[1]), z0 + dz]
                )
                fits.append(least_squares(weighted, start[:free], method="lm"))
    dof = len(tdoa_m) - free
    limit = chi2.ppf(CHI2_P, dof)
    passing = sorted((f for f in fits if 2.0 * f.cost <= limit), key=lambda f: f.cost)
    if not passing:
        return None
    best = passing[0]
    try:
        cov_free = np.linalg.inv(best.jac.T @ best.jac)
        np.linalg.cholesky(cov_free)  # a covariance, not a numerical accident
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov_free)):
        return None
    cov = np.zeros((3, 3))
    cov[:free, :free] = cov_free
    # a passing fit farther than 3 sigma (at least 0.5 m) from the best is a second answer
    reach = max(3.0 * float(np.sqrt(np.trace(cov))), 0.5)
    others = [f for f in passing[1:] if np.linalg.norm(full(f.x) - full(best.x)) > reach]
    runner_up = full(others[0].x) if others else None
    return TdoaFix(full(best.x), cov, 2.0 * float(best.cost), dof, runner_up)


def _independent(world_a: np.ndarray, world_b: np.ndarray) -> int:
    """How many of the TDoAs are independent: the anchors less the connected groups of the
    pairs heard (pairs (0,1) and (2,3) give two, not three)."""
    anchors = {tuple(p) for p in np.vstack([world_a, world_b])}
    parent = {a: a for a in anchors}

    def root(a: tuple[float, ...]) -> tuple[float, ...]:
        while parent[a] != a:
            a = parent[a]
        return a

    for a, b in zip(map(tuple, world_a), map(tuple, world_b), strict=True):
        parent[root(a)] = root(b)
    return len(anchors) - len({root(a) for a in anchors})
