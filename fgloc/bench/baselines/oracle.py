"""The static-node ORACLE: how well a static node could be placed from its own ranges if
everything else were known exactly. It reads the ground truth, so it is a reference for
targets ("within x of a batch fit of one static node with the true UAV path and a Huber
loss"), never an estimator.

For each static node, a robust batch fit of its position to every range it took part in,
with the other end at its TRUE position: the UAV's true path, the other nodes' true tracks,
a ground beacon at its surveyed `anchor` position. Its `altitude` records enter too, as the
estimator gets them. For a hop2 node, which the UAV does not reach, this is the fair reading
of the target: its ranges to hop1 nodes, at those nodes' true positions. Residuals are
normalised by each record's sigma under a Huber loss of width `huber_k` sigmas
(`scipy.optimize.least_squares`). The node's own truth decides only that it is static and
what its error is; the fit starts from a grid search over the plane, not from the truth.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from fgloc.core.records import Altitude, Anchor, Peer, Range, Record, Truth
from fgloc.eval.metrics import TruthTrack, truth_tracks

STATIC_M = 0.1  # a node whose truth moves less than this in every axis is static
RANGE_SIGMA_M = 0.10  # a range without sigma (the reader's default)
ALTITUDE_SIGMA_M = 0.5
GRID_STEP_M = 1.0
GRID_MARGIN_M = 30.0
GRID_RANGES = 400  # ranges scored per grid point, evenly subsampled
STARTS = 3  # grid minima refined, at least `START_SEPARATION_M` apart
START_SEPARATION_M = 5.0


@dataclass(frozen=True)
class OracleFit:
    """One static node's oracle position and its error against its truth (m)."""

    id: str
    group: str
    xyz: tuple[float, float, float]
    error_h_m: float
    error_3d_m: float
    ranges: int
    inlier_share: float  # ranges within `huber_k` sigmas of the fit


@dataclass
class _Rows:
    """One node's observations: ranges to known points, heights."""

    world_p_other: np.ndarray  # n x 3
    range_m: np.ndarray
    range_sigma: np.ndarray
    z_m: np.ndarray
    z_sigma: np.ndarray


def oracle_static_fits(
    records: Sequence[Record], truth: Sequence[Truth], huber_k: float | None = 1.5
) -> list[OracleFit]:
    """The oracle fit of every static node of `truth` that has ranges to a known point.

    `huber_k` None is plain least squares (for comparison)."""
    tracks = truth_tracks(truth)
    anchors = {r.id: np.array(r.xyz, float) for r in records if isinstance(r, Anchor)}
    fits = []
    for node_id, track in sorted(tracks.items()):
        if node_id in anchors or np.ptp(track.xyz, axis=0).max() >= STATIC_M:
            continue
        rows = _rows(node_id, records, tracks, anchors)
        if len(rows.range_m) < 4:
            continue
        fits.append(_fit(node_id, track, rows, huber_k))
    return fits


def _rows(
    node_id: str,
    records: Sequence[Record],
    tracks: dict[str, TruthTrack],
    anchors: dict[str, np.ndarray],
) -> _Rows:
    by_other: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    z, z_sigma = [], []
    for r in records:
        if isinstance(r, Range | Peer) and node_id in (r.a, r.b) and r.a != r.b:
            other = r.b if r.a == node_id else r.a
            sigma = r.sigma if isinstance(r, Range) else r.sigma_range
            by_other[other].append((r.t, r.range, sigma or RANGE_SIGMA_M))
        elif isinstance(r, Altitude) and r.id == node_id:
            z.append(r.z)
            z_sigma.append(r.sigma or ALTITUDE_SIGMA_M)
    points, ranges = [np.zeros((0, 3))], [np.zeros((0, 2))]
    for other, obs in by_other.items():
        t, rng, sig = (np.array(col, float) for col in zip(*obs, strict=True))
        if other in anchors:
            points.append(np.tile(anchors[other], (len(t), 1)))
        elif other in tracks:
            points.append(tracks[other].at(t))
        else:
            continue  # an end with no known position tells the oracle nothing
        ranges.append(np.column_stack([rng, sig]))
    both = np.concatenate(ranges)
    return _Rows(np.concatenate(points), both[:, 0], both[:, 1], np.array(z), np.array(z_sigma))


def _residuals(p: np.ndarray, rows: _Rows) -> np.ndarray:
    dist = np.linalg.norm(rows.world_p_other - p, axis=1)
    return np.concatenate(
        [(dist - rows.range_m) / rows.range_sigma, (p[2] - rows.z_m) / rows.z_sigma]
    )


def _jacobian(p: np.ndarray, rows: _Rows) -> np.ndarray:
    diff = p - rows.world_p_other
    unit = diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-9)[:, None]
    dz = np.zeros((len(rows.z_m), 3))
    dz[:, 2] = 1.0
    return np.vstack([unit / rows.range_sigma[:, None], dz / rows.z_sigma[:, None]])


def _fit(node_id: str, track: TruthTrack, rows: _Rows, huber_k: float | None) -> OracleFit:
    loss, scale = ("huber", huber_k) if huber_k is not None else ("linear", 1.0)
    best = None
    for start in _starts(rows, scale):
        sol = least_squares(
            _residuals, start, _jacobian, args=(rows,), loss=loss, f_scale=scale, x_scale=1.0
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    p = best.x
    true_p = track.xyz.mean(axis=0)
    n = len(rows.range_m)
    inliers = float(np.mean(np.abs(_residuals(p, rows)[:n]) <= (huber_k or 3.0)))
    xyz = (float(p[0]), float(p[1]), float(p[2]))
    err = p - true_p
    return OracleFit(
        node_id,
        track.group,
        xyz,
        float(np.linalg.norm(err[:2])),
        float(np.linalg.norm(err)),
        n,
        inliers,
    )


def _starts(rows: _Rows, scale: float) -> list[np.ndarray]:
    """The lowest robust-cost cells of a horizontal grid around the known ends, a few
    metres apart (a range-only fit has mirror minima)."""
    z0 = float(np.median(rows.z_m)) if len(rows.z_m) else float(np.median(rows.world_p_other[:, 2]))
    pick = np.linspace(0, len(rows.range_m) - 1, min(GRID_RANGES, len(rows.range_m))).astype(int)
    q, r, s = rows.world_p_other[pick], rows.range_m[pick], rows.range_sigma[pick]
    lo = q[:, :2].min(axis=0) - GRID_MARGIN_M
    hi = q[:, :2].max(axis=0) + GRID_MARGIN_M
    gx, gy = np.meshgrid(*(np.arange(lo[i], hi[i], GRID_STEP_M) for i in range(2)))
    cells = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0)])
    cost = np.zeros(len(cells))
    for chunk in np.array_split(np.arange(len(cells)), max(1, len(cells) // 2000)):
        d = np.linalg.norm(cells[chunk, None, :] - q[None, :, :], axis=2)
        cost[chunk] = _huber((d - r) / s, scale).sum(axis=1)
    starts: list[np.ndarray] = []
    for i in np.argsort(cost):
        if all(np.linalg.norm(cells[i] - s0) >= START_SEPARATION_M for s0 in starts):
            starts.append(cells[i])
            if len(starts) == STARTS:
                break
    return starts


def _huber(x: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(x)
    return np.where(a <= k, 0.5 * a**2, k * (a - 0.5 * k))
