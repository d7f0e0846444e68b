"""Where to put the next anchor (PnPLoc §II-D, Fig. 6-7): the paper's three thresholds at one
spot, and how far to move to a spot that meets them.

- T1, off the bisector: the candidate's distance from the perpendicular bisector of one pair
  of deployed anchors (A, B). On it, the candidate closes an isosceles triangle with A and B,
  an equilateral one at the apex. Ranges alone measure it: the signed distance of a point
  from the bisector plane of A and B is (r_A² − r_B²) / (2‖AB‖), positive towards B.
- T2, spacing: the distance to the nearest deployed anchor, at least `t2_m`.
- T3, signal: the third-strongest received power from the deployed anchors, at least
  `t3_dbm`, so that the new anchor ranges with three of them (the weakest of two where only
  two are deployed: the third anchor of a network).

Which bisector counts: that of the *edge* — a pair of deployed anchors that reach each other
(predicted power at least `t3_dbm` through the plan's walls) and that no third anchor sees at
a right angle or wider (the Gabriel graph in plan view, so a side of the network's triangles
and not a long diagonal past another anchor) — whose equilateral apex is nearest the
candidate. The apex of an edge of length s is the circle of points s from both ends; from
ranges, a candidate is x = (r_A² − r_B²) / (2s) along the edge from its midpoint and
ρ = sqrt(r_A² − (x + s/2)²) from its line, so it is sqrt(x² + (ρ − s·√3/2)²) from the apex:
the edge whose triangle the candidate comes closest to completing. An apex that an anchor
already holds (the inner side of an edge) fails T2. The bisector is a 3-D plane, as ranges
see it; for anchors at equal heights it is the plan's bisecting line.

Advice comes from a position (`advise_at`) or from the ranges and received power that a
technician's node measured to the deployed anchors (`advise_measured`); both judge the same
ranges. The move is to the nearest feasible cell of a `PlanMap` (`fgloc.systems.pnploc.plan_map`)
when a floor plan is known, else to the apex of the pair that counts.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.errors import ConfigError, NoAnchorsError
from fgloc.core.records import Anchor, Range, Record
from fgloc.systems.pnploc.floorplan import predicted_rx_dbm
from fgloc.systems.pnploc.thresholds import CANDIDATE_Z_M, Thresholds
from fgloc.world.radio import Wall
from fgloc.world.spaces import Point3

Pair = tuple[str, str]
HALF_SQRT3 = math.sqrt(3.0) / 2.0
# the spot's grid search: 1 m cells up to this many a side (1 km), coarser beyond (anchors
# 100 km apart, a range of 10 km), its cost evaluated this many cells at a time
MAX_GRID_SIDE = 1024
GRID_CHUNK = 65_536
Ranges = np.ndarray | float  # one value or many, elementwise
FeasibleSpotFinder = Callable[[Point3, float], Point3 | None]
"""The nearest feasible spot to a point, with the map's power shifted by the second argument
(dB: what was measured against what the plan predicts; `PlanMap.nearest_feasible`); None if
there is none."""
MIN_MOVE_M = 0.05  # a move shorter than this (it prints as 0.0 m) is no move


@dataclass(frozen=True)
class Check:
    """One threshold at one spot: the measured value, the limit and whether it passes."""

    value: float
    limit: float
    passed: bool


@dataclass(frozen=True)
class Move:
    """Where to go: a target spot, and why that one (`source`)."""

    world_p_from: Point3
    world_p_to: Point3
    source: str

    @property
    def dx_m(self) -> float:
        return self.world_p_to[0] - self.world_p_from[0]

    @property
    def dy_m(self) -> float:
        return self.world_p_to[1] - self.world_p_from[1]

    @property
    def distance_m(self) -> float:
        return math.hypot(self.dx_m, self.dy_m)

    @property
    def direction(self) -> str:
        """The compass direction of the move (x east, y north), one of eight."""
        if self.distance_m == 0:
            return "here"
        names = ("east", "north-east", "north", "north-west", "west", "south-west", "south")
        octant = round(math.degrees(math.atan2(self.dy_m, self.dx_m)) / 45.0) % 8
        return (*names, "south-east")[octant]


@dataclass(frozen=True)
class Advice:
    """The three thresholds at a candidate spot, and a move to a feasible one where needed.

    `t1` is |`offset_m`| from the bisector of `pair` (m, signed towards its second anchor),
    `apex_m` the distance from that pair's equilateral apex, `t2` the distance to `nearest`
    (m), `t3` the third-strongest power (dBm). `heard` are the anchors at or above T3,
    strongest first. `world_p` is the spot (given, or fitted to the ranges; None if they cannot fix
    it); `move` is None when the spot is feasible or no better spot is known, and then
    `no_move` says why and what to do. `t3_offset_db` is the measured T3 less the plan's
    prediction at the spot (0 for a spot judged by the plan), as the move's search took it."""

    t1: Check
    t2: Check
    t3: Check
    pair: Pair
    offset_m: float
    apex_m: float
    nearest: str
    heard: tuple[str, ...]
    world_p: Point3 | None = None
    move: Move | None = None
    no_move: str = ""
    t3_offset_db: float = 0.0

    @property
    def feasible(self) -> bool:
        return self.t1.passed and self.t2.passed and self.t3.passed


def bisector_offset_m(r_a: Ranges, r_b: Ranges, ab_m: Ranges) -> np.ndarray:
    """Signed distance (towards B) from the perpendicular-bisector plane of A and B of a point
    r_a from A and r_b from B, ‖AB‖ = `ab_m`."""
    return np.asarray((np.square(r_a) - np.square(r_b)) / (2.0 * ab_m))


def apex_distance_m(r_a: Ranges, r_b: Ranges, ab_m: Ranges) -> np.ndarray:
    """Distance of that point from the apex circle of A and B (the points ‖AB‖ from both)."""
    x = bisector_offset_m(r_a, r_b, ab_m)
    rho = np.sqrt(np.maximum(np.square(r_a) - np.square(x + ab_m / 2.0), 0.0))
    return np.asarray(np.hypot(x, rho - HALF_SQRT3 * ab_m))


def network_edges(
    anchors: Mapping[str, Point3], walls: tuple[Wall, ...], min_rx_dbm: float
) -> list[Pair]:
    """The edges of the deployed network (names in order): the pairs of the Gabriel graph
    (`gabriel_pairs`) whose ends reach each other at `min_rx_dbm` or more through `walls`;
    every Gabriel pair when none do."""
    pairs = gabriel_pairs(anchors)
    linked = [
        (a, b)
        for a, b in pairs
        if predicted_rx_dbm(np.array(anchors[a]), np.array(anchors[b]), walls)[0] >= min_rx_dbm
    ]
    return linked or pairs


def gabriel_pairs(anchors: Mapping[str, Point3]) -> list[Pair]:
    """The pairs (A, B) that no other anchor sees at a right angle or wider in plan view (none
    inside or on the circle on AB as diameter): the sides of the network's triangles, not the
    long diagonals past other anchors (a square's diagonals are not edges)."""
    names = sorted(anchors)
    xy = np.array([anchors[n][:2] for n in names], dtype=float).reshape(len(names), 2)
    d2 = np.square(xy[:, None, :] - xy[None, :, :]).sum(axis=2)
    out = []
    for i, j in itertools.combinations(range(len(names)), 2):
        others = np.ones(len(names), bool)
        others[[i, j]] = False
        wide = d2[i, others] + d2[j, others] <= d2[i, j] * (1 + 1e-9)
        if not wide.any():
            out.append((names[i], names[j]))
    return out


def judge(
    ranges_m: Mapping[str, float],
    rx_dbm: Mapping[str, float],
    anchors: Mapping[str, Point3],
    edges: Sequence[Pair],
    thresholds: Thresholds,
) -> Advice:
    """The three thresholds from the ranges to the deployed anchors and their received power
    (anchors missing from `rx_dbm` count as not heard). Needs ranges to two anchors."""
    usable = [(a, b) for a, b in edges if a in ranges_m and b in ranges_m]
    if not usable:
        raise ConfigError("the bisector needs ranges to both anchors of a pair of deployed anchors")
    apex = {
        p: float(apex_distance_m(ranges_m[p[0]], ranges_m[p[1]], _dist(anchors, *p)))
        for p in usable
    }
    pair = min(usable, key=lambda p: (apex[p], p))
    offset = float(bisector_offset_m(ranges_m[pair[0]], ranges_m[pair[1]], _dist(anchors, *pair)))
    nearest = min(ranges_m, key=lambda k: (ranges_m[k], k))
    third = third_strongest_dbm(list(rx_dbm.values()), len(anchors))
    th = thresholds
    return Advice(
        t1=Check(abs(offset), th.t1_m, abs(offset) <= th.t1_m),
        t2=Check(ranges_m[nearest], th.t2_m, ranges_m[nearest] >= th.t2_m),
        t3=Check(third, th.t3_dbm, third >= th.t3_dbm),
        pair=pair,
        offset_m=offset,
        apex_m=apex[pair],
        nearest=nearest,
        heard=tuple(
            sorted((k for k, v in rx_dbm.items() if v >= th.t3_dbm), key=lambda k: -rx_dbm[k])
        ),
    )


def third_strongest_dbm(rx_dbm: Sequence[float], n_deployed: int) -> float:
    """The third-highest power of those heard (−inf if fewer than three are heard); with
    only two anchors deployed, the weaker of the two."""
    need = min(3, max(n_deployed, 1))
    ordered = sorted(rx_dbm, reverse=True)
    return float(ordered[need - 1]) if len(ordered) >= need else -math.inf


def advise_at(
    world_p: Point3,
    anchors: Mapping[str, Point3],
    thresholds: Thresholds,
    walls: tuple[Wall, ...] = (),
    feasible_spot: FeasibleSpotFinder | None = None,
) -> Advice:
    """The advice for a spot: its noise-free ranges and predicted power through `walls`."""
    _check_anchors(anchors)
    p = np.asarray(world_p, dtype=float)
    ranges = {k: float(np.linalg.norm(p - np.asarray(v))) for k, v in anchors.items()}
    rx = {k: float(predicted_rx_dbm(p, np.asarray(v), walls)[0]) for k, v in anchors.items()}
    advice = judge(
        ranges, rx, anchors, network_edges(anchors, walls, thresholds.t3_dbm), thresholds
    )
    return _with_move(advice, _point3(p), anchors, feasible_spot)


def advise_measured(
    ranges_m: Mapping[str, float],
    rx_dbm: Mapping[str, float],
    anchors: Mapping[str, Point3],
    thresholds: Thresholds,
    walls: tuple[Wall, ...] = (),
    feasible_spot: FeasibleSpotFinder | None = None,
    z_m: float = CANDIDATE_Z_M,
) -> Advice:
    """The advice from measured ranges and power to deployed anchors; the spot (for the move)
    is fitted to the ranges at height `z_m` when there are three or more. An anchor with no
    range is taken to be far (it cannot be the nearest, nor an end of the pair that counts);
    one with no power is not heard (it does not count for T3)."""
    _check_anchors(anchors)
    known = {k: v for k, v in ranges_m.items() if k in anchors}
    edges = network_edges(anchors, walls, thresholds.t3_dbm)
    advice = judge(
        known, {k: v for k, v in rx_dbm.items() if k in anchors}, anchors, edges, thresholds
    )
    spot = locate_from_ranges(known, anchors, z_m)
    if spot is None:
        why = "" if advice.feasible else "the ranges do not fix the spot (fewer than three): "
        return dataclasses.replace(advice, no_move=why and why + "measure with three in range")
    predicted = advise_at(spot, anchors, thresholds, walls).t3.value
    offset = advice.t3.value - predicted if math.isfinite(advice.t3.value - predicted) else 0.0
    return _with_move(advice, spot, anchors, feasible_spot, offset)


def _with_move(
    advice: Advice,
    world_p: Point3,
    anchors: Mapping[str, Point3],
    feasible_spot: FeasibleSpotFinder | None,
    t3_offset_db: float = 0.0,
) -> Advice:
    """The advice at `world_p`, with a move when it is not feasible: to the finder's spot (its
    power shifted by `t3_offset_db`), or without a finder to the apex of the pair that counts;
    no move, and why, where that spot is none or this one."""
    advice = dataclasses.replace(advice, world_p=world_p, t3_offset_db=t3_offset_db)
    if advice.feasible:
        return advice
    if feasible_spot is not None:
        target = feasible_spot(world_p, t3_offset_db)
        source = "the nearest feasible cell of the floor plan"
    else:
        target = equilateral_apex(world_p, anchors[advice.pair[0]], anchors[advice.pair[1]])
        source = f"the equilateral apex of {advice.pair[0]}-{advice.pair[1]}"
    move = None if target is None else Move(world_p, target, source)
    if move is not None and move.distance_m >= MIN_MOVE_M:
        return dataclasses.replace(advice, move=move)
    return dataclasses.replace(advice, no_move=_no_move(move, source, t3_offset_db))


def _no_move(move: Move | None, source: str, t3_offset_db: float) -> str:
    """Why no spot is advised, and what to do."""
    shifted = (
        f" once its power is shifted by the {t3_offset_db:+.1f} dB measured here against the "
        "plan's prediction"
        if abs(t3_offset_db) >= 0.05
        else ""
    )
    if move is None:
        return (
            f"no better place found: no spot of the floor plan passes{shifted}; relax the "
            "thresholds"
        )
    return (
        f"no better place found: {source} is this spot{shifted}; measure at another spot or "
        "relax the thresholds"
    )


def equilateral_apex(world_p: Point3, world_p_a: Point3, world_p_b: Point3) -> Point3:
    """In plan view, the apex of the equilateral triangle on AB on `world_p`'s side (at its
    height)."""
    a, b, p = (np.asarray(v, dtype=float)[:2] for v in (world_p_a, world_p_b, world_p))
    mid, ab = (a + b) / 2.0, b - a
    normal = np.array([-ab[1], ab[0]]) / (np.linalg.norm(ab) + 1e-12)
    side = 1.0 if float(normal @ (p - mid)) >= 0 else -1.0
    apex = mid + side * HALF_SQRT3 * float(np.linalg.norm(ab)) * normal
    return (float(apex[0]), float(apex[1]), float(world_p[2]))


def locate_from_ranges(
    ranges_m: Mapping[str, float], anchors: Mapping[str, Point3], z_m: float
) -> Point3 | None:
    """The plan position at height `z_m` that fits the ranges best (a 1 m grid search over
    the anchors' box widened by the longest range, coarser beyond `MAX_GRID_SIDE` cells a
    side, then Gauss-Newton); None with fewer than three ranges."""
    names = [k for k in ranges_m if k in anchors]
    if len(names) < 3:
        return None
    world_a = np.array([anchors[k] for k in names], dtype=float)
    r = np.array([ranges_m[k] for k in names])
    dz2 = np.square(world_a[:, 2] - z_m)
    lo, hi = world_a[:, :2].min(axis=0) - r.max(), world_a[:, :2].max(axis=0) + r.max()
    step = max(1.0, float(np.max(hi - lo)) / (MAX_GRID_SIDE - 1))
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    xy = grid[_best_cell(grid, world_a, dz2, r)]
    for _ in range(20):
        diff = xy - world_a[:, :2]
        pred = np.sqrt(np.square(diff).sum(axis=1) + dz2) + 1e-9
        J = diff / pred[:, None]
        step = np.linalg.lstsq(J, r - pred, rcond=None)[0]
        xy = xy + step
        if float(np.linalg.norm(step)) < 1e-9:
            break
    return (float(xy[0]), float(xy[1]), float(z_m))


def _best_cell(grid: np.ndarray, world_a: np.ndarray, dz2: np.ndarray, r: np.ndarray) -> int:
    """The index of the grid cell whose ranges fit `r` best (the first of equals), the cost
    evaluated `GRID_CHUNK` cells at a time."""
    best, best_cost = 0, np.inf
    for start in range(0, len(grid), GRID_CHUNK):
        part = grid[start : start + GRID_CHUNK]
        cost = np.square(np.sqrt(_sq_plan(part, world_a) + dz2) - r).sum(axis=1)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best, best_cost = start + k, float(cost[k])
    return best


def _sq_plan(grid: np.ndarray, world_a: np.ndarray) -> np.ndarray:
    return np.asarray(np.square(grid[:, None, :] - world_a[None, :, :2]).sum(axis=2))


def deployed_anchors(records: Iterable[Record]) -> dict[str, Point3]:
    """The anchors a log's `anchor` records deploy; `NoAnchorsError` if it has none."""
    found = {r.id: r.xyz for r in records if isinstance(r, Anchor)}
    if not found:
        raise NoAnchorsError("the anchors log has no 'anchor' records: nothing is deployed")
    return found


def measured_at(
    records: Iterable[Record], tech: str, anchors: Mapping[str, Point3]
) -> tuple[dict[str, float], dict[str, float]]:
    """The technician node's median range and median received power to each deployed anchor
    from a log's `range` records (power only where records carry `rx_dbm`)."""
    ranges: dict[str, list[float]] = {}
    power: dict[str, list[float]] = {}
    for r in records:
        if not isinstance(r, Range) or tech not in (r.a, r.b):
            continue
        other = r.b if r.a == tech else r.a
        if other in anchors:
            ranges.setdefault(other, []).append(r.range)
            if r.rx_dbm is not None:
                power.setdefault(other, []).append(r.rx_dbm)
    if not ranges:
        raise ConfigError(f"no 'range' records between '{tech}' and a deployed anchor")
    return _medians(ranges), _medians(power)


def _medians(values: dict[str, list[float]]) -> dict[str, float]:
    return {k: float(np.median(v)) for k, v in values.items()}


def _check_anchors(anchors: Mapping[str, Point3]) -> None:
    if len(anchors) < 2:
        raise ConfigError(
            "deployment guidance needs two deployed anchors or more (place the first ones by "
            "tape measure, a side apart)"
        )


def _dist(anchors: Mapping[str, Point3], a: str, b: str) -> float:
    return float(np.linalg.norm(np.subtract(anchors[a], anchors[b])))


def _point3(p: np.ndarray) -> Point3:
    return (float(p[0]), float(p[1]), float(p[2]))
