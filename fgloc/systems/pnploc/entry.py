"""Where a tag that hears only TDoAs is: the robust least-squares point (and, over a window
of time, velocity) of its buffered TDoAs (the paper's per-epoch Levenberg-Marquardt, here
over an aperture), for it to enter the graph.

A window of a walking tag's TDoAs always holds some NLOS excess and a misdetected first
path, so the fit is robust (Huber, at the range kernel's width) and the TDoAs it leaves
beyond `INLIER_SIGMAS` are set aside; it is accepted when the rest are most of them, more of
them are independent than there are unknowns, and they pass a chi-square test. Its
covariance is the inliers' fit's.

With `max_scale` above 1, the TDoAs' noise scale is estimated from the robust fit's residuals
(their MAD, as a variance factor between 1 and `max_scale`: declared sigmas are a floor)
and the inlier band, the chi-square test and the covariance use the scaled sigmas: a
tag whose TDoAs are all noisier than declared (NLOS everywhere, a wrong sigma) still
enters, with a covariance that says so, and the fix carries the scale to the tracker."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from factors import huber_cost

CHI2_P = 0.999  # a fit this unlikely is not the tag's (an NLOS excess, a moved anchor)
HUBER_K = 1.5  # sigmas: where the robust fit stops trusting a residual quadratically
INLIER_SIGMAS = 3.0  # a TDoA farther than this from the robust fit is not used
MIN_INLIER_SHARE = 0.6  # the fit must explain most of the TDoAs, not a chosen few
MIN_MOVING_APERTURE_S = 1.0  # a velocity is fitted over at least this long a window
MAX_SPEED_MPS = 3.5  # a fit walking faster than this is not a person's: refused
ENTRY_WINDOW_S = 2.0  # a TDoA-only entry fits its newest this long (a velocity needs 1 s)
ENTRY_MAX_TDOAS = 240  # of them, evenly thinned to at most this many
Row = TypeVar("Row")


@dataclass(frozen=True)
class TdoaFix:
    world_p: np.ndarray
    cov_p: np.ndarray
    chi2: float
    dof: int
    # another point that fits too (anchors near one plane mirror the tag through it): the
    # fit is not the tag's until a height or another anchor decides
    runner_up_p: np.ndarray | None = None
    world_v: np.ndarray | None = None  # with times: the velocity over the window (m/s)
    outliers: int = 0
    scale: float = 1.0  # the variance factor of the TDoAs' sigmas the fit found

    @property
    def ambiguous(self) -> bool:
        return self.runner_up_p is not None


@dataclass(frozen=True)
class _Problem:
    world_a: np.ndarray
    world_b: np.ndarray
    tdoa_m: np.ndarray
    sigma_m: np.ndarray
    dt_s: np.ndarray  # from the window's middle; zeros for a static fit
    z_fixed_m: float | None
    moving: bool

    @property
    def n_pos(self) -> int:
        return 2 if self.z_fixed_m is not None else 3

    @property
    def free(self) -> int:
        return self.n_pos * (2 if self.moving else 1)

    def position(self, x: np.ndarray, dt_s: np.ndarray | float = 0.0) -> np.ndarray:
        p = x[: self.n_pos] + (x[self.n_pos :] * np.atleast_1d(dt_s)[:, None] if self.moving else 0)
        p = np.atleast_2d(p)
        if self.z_fixed_m is not None:
            p = np.column_stack([p, np.full(len(p), self.z_fixed_m)])
        return p

    def weighted(self, x: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        sel = slice(None) if keep is None else keep
        p = self.position(x, self.dt_s[sel])
        dist_b = np.linalg.norm(self.world_b[sel] - p, axis=1)
        dist_a = np.linalg.norm(self.world_a[sel] - p, axis=1)
        return (dist_b - dist_a - self.tdoa_m[sel]) / self.sigma_m[sel]


def solve_tdoa_position(
    world_a: np.ndarray,
    world_b: np.ndarray,
    tdoa_m: np.ndarray,
    sigma_m: np.ndarray,
    z_fixed_m: float | None = None,
    t_s: np.ndarray | None = None,
    max_scale: float = 1.0,
) -> TdoaFix | None:
    """The point (n x 3 anchor ends, n TDoAs in metres with their sigmas) that fits best,
    from starts spread over the anchors' box; with the TDoAs' times `t_s`, the point at the
    window's middle and a constant velocity. None when too few anchors determine it or no
    start leaves most TDoAs fitting (chi-square, p = 0.999). With `z_fixed_m` the height is
    not estimated."""
    dt = np.zeros(len(tdoa_m)) if t_s is None else t_s - 0.5 * (t_s.min() + t_s.max())
    # a velocity needs an aperture: over a round or two it is noise, not motion
    moving = bool(t_s is not None and np.ptp(dt) >= MIN_MOVING_APERTURE_S)
    prob = _Problem(world_a, world_b, tdoa_m, sigma_m, dt, z_fixed_m, moving)
    if _independent(world_a, world_b) <= prob.n_pos:
        return None  # no more independent TDoAs than unknowns: nothing tests the fit
    fits = [f for f in (_fit(prob, start, max_scale) for start in _starts(prob)) if f is not None]
    if not fits:
        return None
    fits.sort(key=lambda f: f.chi2)
    best = fits[0]
    # a passing fit farther than 3 sigma (at least 0.5 m) from the best is a second answer
    reach = max(3.0 * float(np.sqrt(np.trace(best.cov_p))), 0.5)
    others = [f for f in fits[1:] if np.linalg.norm(f.world_p - best.world_p) > reach]
    return TdoaFix(
        best.world_p,
        best.cov_p,
        best.chi2,
        best.dof,
        others[0].world_p if others else None,
        best.world_v,
        best.outliers,
        best.scale,
    )


GRID_CELLS = 16  # per horizontal axis of the anchors' box, for choosing starts
STARTS = 3  # the best grid cells the robust fit starts from


def _starts(prob: _Problem) -> list[np.ndarray]:
    """The `STARTS` best points of a grid over the anchors' box (at rest), by the robust
    cost of the TDoAs there, each at a different place (heights below and above the
    anchors where the height is free, for the mirror through their plane)."""
    anchors = np.vstack([prob.world_a, prob.world_b])
    lo, hi = anchors.min(axis=0), anchors.max(axis=0)
    z0 = prob.z_fixed_m if prob.z_fixed_m is not None else float(anchors[:, 2].mean())
    xs = np.linspace(lo[0], hi[0], GRID_CELLS)
    ys = np.linspace(lo[1], hi[1], GRID_CELLS)
    zs = [z0] if prob.z_fixed_m is not None else [z0 - 1.0, z0 + 1.0]
    grid = np.array([(x, y, z) for z in zs for x in xs for y in ys])
    dist_b = np.linalg.norm(prob.world_b[None, :, :] - grid[:, None, :], axis=2)
    dist_a = np.linalg.norm(prob.world_a[None, :, :] - grid[:, None, :], axis=2)
    z = np.abs((dist_b - dist_a - prob.tdoa_m[None, :]) / prob.sigma_m[None, :])
    cost = huber_cost(z, HUBER_K).sum(axis=1)
    cell = max(float(hi[0] - lo[0]), float(hi[1] - lo[1]), 1.0) / GRID_CELLS
    chosen: list[np.ndarray] = []
    for k in np.argsort(cost):
        if all(np.linalg.norm(grid[k] - c) > 3.0 * cell for c in chosen):
            chosen.append(grid[k])
        if len(chosen) == STARTS * len(zs):
            break
    v = np.zeros(prob.n_pos) if prob.moving else np.zeros(0)
    return [np.concatenate([c[: prob.n_pos], v]) for c in chosen]


def _fit(prob: _Problem, start: np.ndarray, max_scale: float = 1.0) -> TdoaFix | None:
    """A robust fit from `start`, then plain least squares on the TDoAs it explains; None
    unless those are most of them, determine the point and pass the chi-square test (on
    sigmas scaled by what the robust fit's residuals say, up to `max_scale`)."""
    robust = least_squares(prob.weighted, start, loss="huber", f_scale=HUBER_K)
    z = np.abs(prob.weighted(robust.x))
    scale = 1.0
    if max_scale > 1.0:
        scale = min(max((1.4826 * float(np.median(z))) ** 2, 1.0), max_scale)
    keep = z <= INLIER_SIGMAS * np.sqrt(scale)
    n_in = int(keep.sum())
    if n_in < MIN_INLIER_SHARE * len(keep) or n_in <= prob.free:
        return None
    if _independent(prob.world_a[keep], prob.world_b[keep]) <= prob.n_pos:
        return None
    fit = least_squares(lambda x: prob.weighted(x, keep), robust.x, method="lm")
    dof = n_in - prob.free
    cost = 2.0 * float(fit.cost) / scale
    if cost > chi2.ppf(CHI2_P, dof):
        return None
    try:
        cov_x = scale * np.linalg.inv(fit.jac.T @ fit.jac)
        np.linalg.cholesky(cov_x)  # a covariance, not a numerical accident
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov_x)):
        return None
    n = prob.n_pos
    cov = np.zeros((3, 3))
    cov[:n, :n] = cov_x[:n, :n]
    world_v = None
    if prob.moving:
        world_v = np.zeros(3)
        world_v[:n] = fit.x[n:]
        if np.linalg.norm(world_v[:2]) > MAX_SPEED_MPS:
            return None
    outliers = len(keep) - n_in
    return TdoaFix(prob.position(fit.x)[0], cov, cost, dof, None, world_v, outliers, scale)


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


def entry_rows(rows: list[Row]) -> list[Row]:
    """At most `ENTRY_MAX_TDOAS` of `rows`, evenly spaced, the newest kept."""
    step = int(np.ceil(len(rows) / ENTRY_MAX_TDOAS))
    return rows[::-1][::step][::-1] if step > 1 else rows
