"""Maps of a floor plan for anchor planning (PnPLoc §II-D, Fig. 7): where the next anchor may
go by T1-T3 (`fgloc.systems.pnploc.plan`), and the expected
error of a tag with the anchors deployed.

The floor's bounding box is cut into square cells of `cell_m`; each cell is judged at its
centre. The next anchor is judged at `candidate_z_m`, tags at `tag_z_m`, with the received
power the plan's walls predict (`predicted_rx_dbm`, no noise).

Expected error: the anchors range each other by a `ranging_schedule` over the links whose
power reaches T3; a tag hears the anchors at or above T3 and gets one TDoA from each
scheduled exchange both of whose ends it hears. With a TDoA σ of `sigma_m` and its height
known, the error is sqrt(trace(position_cov)): the RMS horizontal error, infinite where the
TDoAs do not fix the tag, NaN off the floor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.systems.pnploc.floorplan import anchor_array, rx_dbm_of, wall_loss_db
from fgloc.systems.pnploc.gdop import position_cov
from fgloc.systems.pnploc.plan import (
    CANDIDATE_Z_M,
    Pair,
    Thresholds,
    apex_distance_m,
    bisector_offset_m,
    network_edges,
)
from fgloc.systems.pnploc.schedule import DEFAULT_MAX_RESPONDERS, ranging_schedule
from fgloc.world.spaces import TAG_Z_M, Point3, Space

MAX_CELLS = 400_000


@dataclass(frozen=True)
class MapSummary:
    """The expected error over the covered floor (where the TDoAs fix a tag), the share of the
    floor covered, and the feasible area for the next anchor."""

    median_error_m: float
    p90_error_m: float
    covered_share: float
    feasible_m2: float
    floor_m2: float


@dataclass(frozen=True)
class PlanMap:
    """Per-cell maps, indexed [row, column] = [y, x] with y and x rising (cell centres `ys`,
    `xs`). `t1_m`, `t2_m`, `t3_dbm` are the thresholds' values for an anchor at the cell."""

    xs: np.ndarray
    ys: np.ndarray
    cell_m: float
    inside: np.ndarray
    t1_m: np.ndarray
    t2_m: np.ndarray
    t3_dbm: np.ndarray
    feasible: np.ndarray
    error_m: np.ndarray
    thresholds: Thresholds
    candidate_z_m: float

    def nearest_feasible(self, world_p: Point3, t3_offset_db: float = 0.0) -> Point3 | None:
        """The centre of the feasible cell nearest `world_p` in plan view (at the candidate
        height), or None when no cell is feasible; with `t3_offset_db`, feasible with each
        cell's T3 shifted by it (what was measured at a spot against the plan's prediction)."""
        feasible = self.feasible
        if t3_offset_db:
            th = self.thresholds
            passes = (self.t1_m <= th.t1_m) & (self.t2_m >= th.t2_m)
            feasible = self.inside & passes & (self.t3_dbm + t3_offset_db >= th.t3_dbm)
        iy, ix = np.nonzero(feasible)
        if len(ix) == 0:
            return None
        d2 = np.square(self.xs[ix] - world_p[0]) + np.square(self.ys[iy] - world_p[1])
        k = int(np.argmin(d2))
        return (float(self.xs[ix[k]]), float(self.ys[iy[k]]), self.candidate_z_m)

    @property
    def covered(self) -> np.ndarray:
        """The floor cells where the TDoAs fix a tag."""
        return np.asarray(self.inside & np.isfinite(self.error_m))

    def summary(self, over: np.ndarray | None = None) -> MapSummary:
        """Error statistics over the covered cells, or over the cells of the mask `over`
        (another map's `covered`, to compare two deployments on the same floor; where this
        map does not cover such a cell its error counts as infinite)."""
        cells = self.covered if over is None else np.asarray(over)
        errors = np.sort(np.where(self.covered, self.error_m, math.inf)[cells])
        cell_m2 = self.cell_m**2
        return MapSummary(
            median_error_m=_quantile(errors, 0.5),
            p90_error_m=_quantile(errors, 0.9),
            covered_share=float(self.covered.sum()) / max(int(self.inside.sum()), 1),
            feasible_m2=float(self.feasible.sum()) * cell_m2,
            floor_m2=float(self.inside.sum()) * cell_m2,
        )


def _quantile(sorted_errors: np.ndarray, q: float) -> float:
    """The q-quantile of errors that may include infinities (inf if none, or if it is one)."""
    if len(sorted_errors) == 0:
        return math.inf
    if np.isfinite(sorted_errors).all():
        return float(np.quantile(sorted_errors, q))
    return float(sorted_errors[min(int(q * len(sorted_errors)), len(sorted_errors) - 1)])


def plan_map(
    space: Space,
    anchors: Mapping[str, Point3],
    thresholds: Thresholds,
    cell_m: float = 0.5,
    sigma_m: float = 0.1,
    candidate_z_m: float = CANDIDATE_Z_M,
    tag_z_m: float = TAG_Z_M,
    max_responders: int = DEFAULT_MAX_RESPONDERS,
) -> PlanMap:
    """The feasibility and expected-error maps of `space` with `anchors` deployed."""
    xs, ys, inside = floor_grid(space, cell_m)
    names, world_a = anchor_array(anchors)
    if len(names) < 2:
        raise ConfigError("a plan map needs two deployed anchors or more")
    if sigma_m <= 0:
        raise ConfigError("the TDoA sigma must be > 0 m")
    gx, gy = np.meshgrid(xs, ys)
    plan_xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    loss = np.stack([wall_loss_db(plan_xy, a, space.walls) for a in world_a], axis=1)
    at = _at_height(plan_xy, candidate_z_m)
    edges = network_edges(anchors, space.walls, thresholds.t3_dbm)
    t1, t2, t3 = threshold_maps(at, world_a, names, edges, loss)
    feasible = (
        inside.ravel()
        & (t1 <= thresholds.t1_m)
        & (t2 >= thresholds.t2_m)
        & (t3 >= thresholds.t3_dbm)
    )
    error = expected_error_m(
        _at_height(plan_xy, tag_z_m),
        anchors,
        space,
        loss,
        thresholds.t3_dbm,
        sigma_m,
        max_responders,
    )
    error[~inside.ravel()] = np.nan
    shape = inside.shape
    return PlanMap(
        xs, ys, cell_m, inside, t1.reshape(shape), t2.reshape(shape), t3.reshape(shape),
        feasible.reshape(shape), error.reshape(shape), thresholds, candidate_z_m,
    )  # fmt: skip


def floor_grid(space: Space, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell centres over the floor's bounding box (xs, ys) and which lie on the floor."""
    if not (cell_m > 0 and math.isfinite(cell_m)):
        raise ConfigError("the cell size must be > 0 m")
    box = np.array(space.outline)
    x0, y0 = box[:, 0].min(), box[:, 1].min()
    x1, y1 = box[:, 2].max(), box[:, 3].max()
    nx, ny = math.ceil((x1 - x0) / cell_m), math.ceil((y1 - y0) / cell_m)
    if nx * ny > MAX_CELLS:
        raise ConfigError(f"{nx} x {ny} cells is too many: use a larger --cell-m")
    xs = x0 + cell_m * (np.arange(nx) + 0.5)
    ys = y0 + cell_m * (np.arange(ny) + 0.5)
    inside = np.array([[space.contains(float(x), float(y)) for x in xs] for y in ys])
    return xs, ys, inside


def threshold_maps(
    world_p: np.ndarray,
    world_a: np.ndarray,
    names: list[str],
    edges: list[Pair],
    loss_db: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T1, T2 and T3 values at each point (n x 3) for anchors `world_a` (m x 3, named
    `names`), with the wall loss of each point-anchor path `loss_db` (n x m)."""
    ranges = np.linalg.norm(world_p[:, None, :] - world_a[None, :, :], axis=2)
    rx = rx_dbm_of(ranges, loss_db)
    need = min(3, len(names))
    t3 = -np.sort(-rx, axis=1)[:, need - 1]
    index = {n: k for k, n in enumerate(names)}
    ia = np.array([index[a] for a, _ in edges])
    ib = np.array([index[b] for _, b in edges])
    ab = np.linalg.norm(world_a[ia] - world_a[ib], axis=1)
    r_a, r_b = ranges[:, ia], ranges[:, ib]
    choice = np.argmin(apex_distance_m(r_a, r_b, ab), axis=1)  # the first of ties: name order
    rows = np.arange(len(world_p))
    t1 = np.abs(bisector_offset_m(r_a[rows, choice], r_b[rows, choice], ab[choice]))
    return t1, ranges.min(axis=1), t3


def expected_error_m(
    world_p_tag: np.ndarray,
    anchors: Mapping[str, Point3],
    space: Space,
    loss_db: np.ndarray,
    hear_dbm: float,
    sigma_m: float,
    max_responders: int = DEFAULT_MAX_RESPONDERS,
) -> np.ndarray:
    """The expected RMS horizontal error of a tag at each point (n x 3) from the TDoAs of the
    scheduled exchanges it hears (module docstring); `loss_db` as in `threshold_maps`."""
    names, world_a = anchor_array(anchors)
    index = {n: k for k, n in enumerate(names)}
    schedule = ranging_schedule(
        _reach(anchors, space, hear_dbm), anchors, max_responders=max_responders
    )
    ia = np.array([index[a] for a, _ in schedule.pairs], dtype=int)
    ib = np.array([index[b] for _, b in schedule.pairs], dtype=int)
    ranges = np.linalg.norm(world_p_tag[:, None, :] - world_a[None, :, :], axis=2)
    heard = rx_dbm_of(ranges, loss_db) >= hear_dbm
    out = np.full(len(world_p_tag), math.inf)
    for k, p in enumerate(world_p_tag):
        use = heard[k, ia] & heard[k, ib]
        if use.any():
            cov = position_cov(p, world_a[ia[use]], world_a[ib[use]], sigma_m, height_known=True)
            if cov is not None:
                out[k] = math.sqrt(float(np.trace(cov)))
    return out


def _reach(anchors: Mapping[str, Point3], space: Space, hear_dbm: float) -> dict[str, set[str]]:
    """Which anchors each anchor reaches at `hear_dbm` or more through the plan's walls."""
    names, world_a = anchor_array(anchors)
    reach: dict[str, set[str]] = {n: set() for n in names}
    for k, a in enumerate(names):
        ranges = np.linalg.norm(world_a - world_a[k], axis=1)
        rx = rx_dbm_of(ranges, wall_loss_db(world_a, world_a[k], space.walls))
        reach[a] = {names[j] for j in np.nonzero(rx >= hear_dbm)[0] if j != k}
    return reach


def _at_height(plan_xy: np.ndarray, z_m: float) -> np.ndarray:
    return np.column_stack([plan_xy, np.full(len(plan_xy), z_m)])
