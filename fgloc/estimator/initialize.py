"""Location(-velocity) solver over a synthetic aperture (TrackIO §3.1.1, eq. 2 with eq. 3).

Given ranges r_i at times t_i to other ends at known (or estimated) positions c_i, find the
position p of a node at a reference time t_ref, and with `static=False` its velocity v, with

    |p + v (t_i - t_ref) - c_i| = r_i     for all i,

optionally with the height fixed (a known floor). The fgloc tracker uses it to bring a node
into the graph; the baselines use it (TrackIO's in the paper's squared-range form). Several
starting points are tried; distinct minima of nearly equal cost (the mirror image across a
straight flight line) are reported as ambiguity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from fgloc.core.config import InitConfig

AMBIGUITY_DELTA_COST = 8.0  # half a chi-square difference of 16: four sigmas
DISTINCT_M = 3.0
OUTLIER_SIGMAS = 4.0  # a range this far off the fit is an outlier (p = 6e-5 if Gaussian)
MAX_OUTLIER_SHARE = 0.25  # more outliers than this and the fit itself is in doubt
CONSISTENCY_P = 1e-3  # the inliers' chi-square test: reject a fit this unlikely


@dataclass(frozen=True)
class Aperture:
    """The tuples <time, other end position, range, sigma> of one node, as arrays."""

    t_s: np.ndarray
    world_c: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def span_s(self) -> float:
        return float(self.t_s.max() - self.t_s.min()) if len(self) else 0.0

    @property
    def spread_m(self) -> float:
        """How far apart the other ends were (RMS distance from their centroid)."""
        if not len(self):
            return 0.0
        dev = self.world_c - self.world_c.mean(axis=0)
        return float(np.sqrt((dev**2).sum(axis=1).mean()))


@dataclass(frozen=True)
class LvSolution:
    t_ref: float
    world_p: np.ndarray
    world_v: np.ndarray
    cov: np.ndarray  # 6x6 over (p, v); rows of fixed quantities are zero
    cost: float
    rms_sigmas: float
    ambiguous: bool
    runner_up_p: np.ndarray | None
    normalized_residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dim: int = 3  # unknowns solved for

    @property
    def sigma_p_m(self) -> float:
        """Horizontal position sigma."""
        return float(np.sqrt(self.cov[0, 0] + self.cov[1, 1]))

    def weakest_direction(self) -> tuple[np.ndarray, float]:
        """The world direction the ranges determine least (unit vector), with the position
        sigma along it (m): the largest principal axis of the position covariance."""
        eigval, eigvec = np.linalg.eigh(self.cov[:3, :3])
        return eigvec[:, -1], float(np.sqrt(max(eigval[-1], 0.0)))

    def inconsistency(self) -> str | None:
        """Why the ranges do not fit one node, or None: too many outliers, or the inliers'
        squared residuals failing a chi-square test at p = 1e-3 for their degrees of freedom."""
        r = self.normalized_residuals
        inlier = np.abs(r) <= OUTLIER_SIGMAS
        n_out = int(np.sum(~inlier))
        if n_out > MAX_OUTLIER_SHARE * len(r):
            return f"{n_out} of {len(r)} ranges are more than {OUTLIER_SIGMAS:.0f} sigma off"
        dof = int(np.sum(inlier)) - self.dim
        if dof < 1:
            return f"{int(np.sum(inlier))} consistent ranges for {self.dim} unknowns"
        stat = float(np.sum(r[inlier] ** 2))
        if stat > chi2.ppf(1.0 - CONSISTENCY_P, dof):
            return f"ranges disagree (chi-square {stat:.0f} for {dof} dof)"
        return None


@dataclass(frozen=True)
class _Model:
    """Which unknowns are solved: horizontal or 3-D position, with or without velocity."""

    t_ref: float
    z_fixed: float | None
    static: bool
    squared: bool
    vel_sigma: float | None

    @property
    def axes(self) -> int:
        return 2 if self.z_fixed is not None else 3

    @property
    def dim(self) -> int:
        return self.axes * (1 if self.static else 2)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.axes
        p, v = np.zeros(3), np.zeros(3)
        p[:n] = x[:n]
        if self.z_fixed is not None:
            p[2] = self.z_fixed
        if not self.static:
            v[:n] = x[n : 2 * n]
        return p, v

    def residuals(self, x: np.ndarray, ap: Aperture) -> np.ndarray:
        p, v = self.unpack(x)
        dist = np.linalg.norm(p + np.outer(ap.t_s - self.t_ref, v) - ap.world_c, axis=1)
        if self.squared:  # eq. (2): squared distances, scaled to metres near the solution
            res = (dist**2 - ap.range_m**2) / (2.0 * np.maximum(ap.range_m, 1.0) * ap.sigma_m)
        else:
            res = (dist - ap.range_m) / ap.sigma_m
        if self.static or self.vel_sigma is None:
            return res
        return np.concatenate([res, v[: self.axes] / self.vel_sigma])

    def jacobian(self, x: np.ndarray, ap: Aperture) -> np.ndarray:
        p, v = self.unpack(x)
        dt = ap.t_s - self.t_ref
        diff = p + np.outer(dt, v) - ap.world_c
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        if self.squared:
            d_dpos = 2.0 * diff / (2.0 * np.maximum(ap.range_m, 1.0) * ap.sigma_m)[:, None]
        else:
            d_dpos = diff / (dist * ap.sigma_m)[:, None]
        n = self.axes
        if self.static:
            return d_dpos[:, :n]
        J = np.hstack([d_dpos[:, :n], d_dpos[:, :n] * dt[:, None]])
        if self.vel_sigma is None:
            return J
        return np.vstack([J, np.hstack([np.zeros((n, n)), np.eye(n) / self.vel_sigma])])

    def starts(
        self, ap: Aperture, guess: np.ndarray | None, guess_v: np.ndarray | None = None
    ) -> list[np.ndarray]:
        points = _grid_minima(ap, self.z_fixed)
        if guess is not None:
            points.insert(0, np.asarray(guess, dtype=float))
        n = self.axes
        out = [np.concatenate([p[:n], np.zeros(0 if self.static else n)]) for p in points]
        if guess is not None and guess_v is not None and not self.static:
            out[0][n:] = np.asarray(guess_v, dtype=float)[:n]
        return out


def solve_lv(
    ap: Aperture,
    t_ref: float,
    z_fixed: float | None = None,
    guess_p: np.ndarray | None = None,
    squared: bool = False,
    robust: bool = True,
    vel_sigma_mps: float | None = None,
    max_speed_mps: float | None = None,
    static: bool = False,
    multi_start: bool = True,
    guess_v: np.ndarray | None = None,
) -> LvSolution | None:
    """Best (p, v) at `t_ref` over the aperture, or None when the problem has no solution.

    `static` solves the position alone (v = 0); without `multi_start` only `guess_p` is
    tried (tracking from the previous solution). `vel_sigma_mps` adds a zero-mean prior on
    the velocity: it tells a walker ahead of the UAV from its mirror image behind it, which
    would need an implausible speed; minima faster than `max_speed_mps` are discarded."""
    model = _Model(t_ref, z_fixed, static, squared, vel_sigma_mps)
    if len(ap) < model.dim + 1:
        return None
    starts = model.starts(ap, guess_p, guess_v)[: None if multi_start or guess_p is None else 1]
    fits = [
        least_squares(
            model.residuals,
            x0,
            jac=model.jacobian,
            args=(ap,),
            loss="soft_l1" if robust else "linear",
            f_scale=3.0,
            method="trf",
            max_nfev=60,
        )
        for x0 in starts
        if np.all(np.isfinite(model.residuals(x0, ap)))  # a range of 1e300 overflows
    ]
    if max_speed_mps is not None:
        fits = [f for f in fits if np.linalg.norm(model.unpack(f.x)[1]) <= max_speed_mps]
    if not fits:
        return None
    fits.sort(key=lambda f: f.cost)
    best = fits[0]
    p, v = model.unpack(best.x)
    runner = next(
        (f for f in fits[1:] if np.linalg.norm(model.unpack(f.x)[0] - p) > DISTINCT_M), None
    )
    ambiguous = runner is not None and runner.cost - best.cost < AMBIGUITY_DELTA_COST
    return LvSolution(
        t_ref=t_ref,
        world_p=p,
        world_v=v,
        cov=_covariance(best.jac, model),
        cost=float(best.cost),
        rms_sigmas=float(np.sqrt(np.mean(best.fun[: len(ap)] ** 2))),
        ambiguous=bool(ambiguous),
        runner_up_p=model.unpack(runner.x)[0] if runner is not None else None,
        normalized_residuals=_range_residuals(model, best.x, ap),
        dim=model.dim,
    )


def _range_residuals(model: _Model, x: np.ndarray, ap: Aperture) -> np.ndarray:
    """(measured - fitted distance) / sigma of every range: the plain, not squared, form."""
    plain = _Model(model.t_ref, model.z_fixed, model.static, False, None)
    return -plain.residuals(x, ap)


GRID_STEP_M = 1.0
GRID_CANDIDATES = 4  # basins started from: a second mode must be found to be reported
GRID_MAX_SIDE = 512  # cells a side at most: beyond a reach of 255 m the step grows instead
GRID_CHUNK_VALUES = 1 << 18  # cells x ranges evaluated at once (2 MB per array)


def _grid_minima(ap: Aperture, z_fixed: float | None) -> list[np.ndarray]:
    """Starting points from a global search: the static cost on a horizontal grid around the
    other ends (out to the longest range), its best cell and the best cells of other basins.

    The grid is 1 m cells out to a reach of 255 m, and at most `GRID_MAX_SIDE` cells a side
    beyond (coarser cells: a start, refined by the solver), so that no range can make it
    unbounded; its cost is evaluated in chunks of `GRID_CHUNK_VALUES`."""
    center = ap.world_c.mean(axis=0)
    reach = float(ap.range_m.max()) + 2.0
    if not math.isfinite(reach) or not np.all(np.isfinite(center)):
        return []
    step = GRID_STEP_M
    if 2.0 * reach / step + 2.0 > GRID_MAX_SIDE:
        step = 2.0 * reach / (GRID_MAX_SIDE - 2)
    axis = np.arange(-reach, reach + step, step)
    gx, gy = np.meshgrid(center[0] + axis, center[1] + axis, indexing="ij")
    z = z_fixed if z_fixed is not None else float(center[2])
    cells = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    cost = _grid_cost(cells, ap)
    picked: list[np.ndarray] = []
    open_cells = np.ones(len(cells), dtype=bool)  # not within 3 steps of a picked cell
    while len(picked) < GRID_CANDIDATES and open_cells.any():
        best = int(np.argmin(np.where(open_cells, cost, np.inf)))
        picked.append(cells[best])
        open_cells &= np.linalg.norm(cells[:, :2] - cells[best, :2], axis=1) > 3.0 * step
    return picked


def _grid_cost(cells: np.ndarray, ap: Aperture) -> np.ndarray:
    """The soft-l1 static cost of every cell (robust to outliers), a chunk of cells at a time:
    each cell's sum is the same whatever the chunk."""
    cost = np.empty(len(cells))
    rows = max(1, GRID_CHUNK_VALUES // max(len(ap), 1))
    for start in range(0, len(cells), rows):
        part = cells[start : start + rows]
        dist = np.linalg.norm(part[:, None, :] - ap.world_c[None, :, :], axis=2)
        r = (dist - ap.range_m[None, :]) / ap.sigma_m[None, :]
        cost[start : start + rows] = np.sum(np.sqrt(1.0 + r * r) - 1.0, axis=1)
    return cost


def _covariance(jac: np.ndarray, model: _Model) -> np.ndarray:
    info = jac.T @ jac
    try:
        small = np.linalg.inv(info + 1e-9 * np.eye(len(info)))
    except np.linalg.LinAlgError:
        small = np.eye(len(info)) * 1e6
    n = model.axes
    idx = list(range(n)) + ([] if model.static else [3 + i for i in range(n)])
    cov = np.zeros((6, 6))
    cov[np.ix_(idx, idx)] = small
    return cov


MAX_INDOOR_SPEED_MPS = 3.5  # a fit faster than this is not an indoor node's


def static_or_moving(
    ap: Aperture, t_ref: float, z_fixed: float | None, cfg: InitConfig
) -> tuple[LvSolution | None, LvSolution | None, bool]:
    """Model selection on an aperture: the static and the constant-velocity fit (None where
    one has no solution), and whether the moving one wins: it explains the aperture better
    by more than `cfg.moving_delta_cost`, or it alone has a solution."""
    still = solve_lv(ap, t_ref, z_fixed=z_fixed, static=True)
    moving = solve_lv(
        ap,
        t_ref,
        z_fixed=z_fixed,
        guess_p=still.world_p if still is not None else None,
        vel_sigma_mps=cfg.vel_sigma_mps / 2,
        max_speed_mps=MAX_INDOOR_SPEED_MPS,
        multi_start=still is None,
    )
    if moving is None:
        return still, None, False
    return still, moving, still is None or still.cost - moving.cost > cfg.moving_delta_cost
