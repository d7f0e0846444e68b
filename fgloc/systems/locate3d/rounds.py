"""Planning where the candidates do not say which links will give angles (Locate3D §2.2.1
with `angle_ok` absent, as the log format allows: before measuring, a node's heading is
unknown, so nothing says whom its antenna will face).

The plan is then made in two rounds, measure in between:

1. `first_round`: a spanning tree of the candidates, nothing more (angles are as likely on
   every link, so rigidity cannot be planned yet). Each node that finds a neighbour inside
   its field of view learns that bearing in its own body frame, and its heading is the
   layout's direction to the neighbour less the bearing. The layout's error across a link
   is about the same whatever its length, so the heading's error falls as 1/r: the tree
   is the one of the longest links (the minimum spanning tree by 1/r²), the tree that
   tells the most nodes their heading best.
2. `next_round`, from what the first measured:
   - a coarse layout: every node where its candidates' rough ranges (and the measured
     ranges, far tighter) put it: a landmark MDS, then a robust least squares on native
     GTSAM range factors, the anchors held (`coarse_layout`);
   - each node's heading from its measured bearings against the layout's directions, and
     the spread of those (`headings`): estimated, never declared;
   - for every link not yet measured, whether each end will see the other: the layout's
     direction in the end's levelled, turned frame, inside the field of view by
     `VIEW_MARGIN_SIGMAS` of the heading's spread (`predicted_views`);
   - the edge plan again (`plan_edges`), on those views, with what was measured already in
     it and counted against the budget of links.

What the second round's links then deliver is measured, and `fgloc network` solves every
link of both rounds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from factors.peer import body_unit
from fgloc.core.records import Attitude, Candidate, Measure, Peer, Record
from fgloc.eval.align import fit_rigid
from fgloc.systems.locate3d.initialize import LANDMARKS, _landmark_mds, tilt_of
from fgloc.systems.locate3d.network import FOV_RAD
from fgloc.systems.locate3d.plan import (
    ANCHORS_VERTEX,
    EdgePlan,
    plan_edges,
    spanning_tree,
    tree_pairs,
)

ROUGH_SPREAD = 0.2  # of a range from signal strength, relative (a start: the fit is robust)
MEASURED_SIGMA_M = 0.3  # a measured range in the coarse layout (its NLOS tail included)
VIEW_MARGIN_SIGMAS = 2.0  # a link is planned as seen only this far inside the view
ROUNDS_LINKS_PER_NODE = 2.5  # both rounds together
COARSE_ITERATIONS = 50
LAYOUT_STARTS = 3  # landmark draws: the layout with the least robust error is kept


def angles_unknown(candidates: Iterable[Candidate]) -> bool:
    """Whether any candidate leaves `angle_ok` out: the plan is then made in rounds."""
    return any(c.angle_ok is None for c in candidates)


def first_round(candidates: Sequence[Candidate], anchors: Iterable[str]) -> EdgePlan:
    """The links to measure first: the spanning tree by 1/r² (the longest links; anchors
    one vertex, as in `plan_edges`), measure records marked `"round": 1`. Candidates
    without a range estimate are left out."""
    anchor_set = set(anchors)
    vertex = lambda n: ANCHORS_VERTEX if n in anchor_set else n  # noqa: E731
    best: dict[tuple[str, str], tuple[float, Candidate]] = {}
    for c in candidates:
        u, v = sorted((vertex(c.a), vertex(c.b)))
        if u == v or c.range_est is None or c.range_est <= 0:
            continue
        w = 1.0 / float(c.range_est) ** 2
        if (u, v) not in best or w < best[(u, v)][0]:
            best[(u, v)] = (w, c)
    if not best:
        return EdgePlan([], 0, 0.0)
    pairs = sorted(best)
    names, graph, tree = spanning_tree(pairs, [best[p][0] for p in pairs])
    chosen = sorted(tree_pairs(names, tree))
    measures = [Measure(best[p][1].a, best[p][1].b, {"round": 1}) for p in chosen]
    components = int(connected_components(graph, directed=False)[0])
    return EdgePlan(measures, components, float(sum(best[p][0] for p in chosen)))


@dataclass(frozen=True)
class Headings:
    yaw: dict[str, float]  # rad, of nodes that saw a neighbour
    spread_rad: float  # of one bearing's heading about its node's (layout and angle noise)
    bearings: dict[str, int]  # how many bearings each heading is from


@dataclass(frozen=True)
class NextRound:
    plan: EdgePlan  # the new links only
    measured: int  # links the first round measured
    headings: Headings
    layout: dict[str, np.ndarray]
    views: dict[tuple[str, str], bool]
    anchored: bool = True  # the layout turned onto four anchors or more (else its own frame)


def next_round(
    candidates: Sequence[Candidate],
    anchors: Mapping[str, np.ndarray],
    measured: Sequence[Record],
    links_per_node: float = ROUNDS_LINKS_PER_NODE,
) -> NextRound:
    """The links to measure next, planned on what the measured records (`peer`,
    `attitude`) say of each node's heading."""
    peers = [r for r in measured if isinstance(r, Peer)]
    tilts = {r.id: tilt_of(r.roll, r.pitch) for r in measured if isinstance(r, Attitude)}
    layout = coarse_layout(candidates, anchors, peers)
    heads = headings(layout, peers, tilts)
    views = predicted_views(candidates, layout, heads, tilts)
    sees: dict[tuple[str, str], bool] = {}
    done: set[tuple[str, str]] = set()
    for p in peers:
        if p.a == p.b:
            continue
        done.add(_pair(p.a, p.b))
        sees[(p.a, p.b)] = sees.get((p.a, p.b), False) or p.azimuth is not None
    for (a, b), seen in sees.items():
        views[(a, b)] = seen
    for a, b in done:
        views.setdefault((a, b), False)
        views.setdefault((b, a), False)
    plan = plan_edges(
        candidates, anchors, views=views, measured=done, links_per_node=links_per_node
    )
    anchored = sum(1 for a in anchors if a in layout) >= 4
    return NextRound(plan, len(done), heads, layout, views, anchored)


def coarse_layout(
    candidates: Sequence[Candidate],
    anchors: Mapping[str, np.ndarray],
    peers: Sequence[Peer] = (),
) -> dict[str, np.ndarray]:
    """Where the rough ranges put every node: shortest paths over them, a landmark MDS,
    Levenberg-Marquardt on native range factors (Huber, σ `ROUGH_SPREAD` of each range;
    measured ranges σ `MEASURED_SIGMA_M`) in a frame of its own; then, with four anchors
    or more, that shape turned onto them (a mirror allowed: distances cannot tell) and
    solved again with the anchors held. The shape is solved before the anchors pull on
    it: held from the start, a few anchors fold the layout into a wrong minimum. A landmark
    MDS of shortest paths can itself start in a fold the solve does not leave: it is drawn
    `LAYOUT_STARTS` times (other landmarks) and the shape that fits the ranges best kept."""
    ranges: dict[tuple[str, str], float] = {}
    for c in candidates:
        if c.range_est is not None and c.range_est > 0 and c.a != c.b:
            ranges.setdefault(_pair(c.a, c.b), float(c.range_est))
    names = sorted({n for pair in ranges for n in pair} | set(anchors))
    index = {n: i for i, n in enumerate(names)}
    if not names:
        return {}
    rows = np.array([index[a] for a, _ in ranges], dtype=int)
    cols = np.array([index[b] for _, b in ranges], dtype=int)
    rough = np.array(list(ranges.values()))
    fits = [
        _solve_layout(names, rows, cols, rough, peers, index, start, {})
        for start in (_mds_start(names, rows, cols, rough, k) for k in range(LAYOUT_STARTS))
    ]
    free = min(fits, key=lambda fit: fit[1])[0]
    known = [index[a] for a in sorted(anchors) if a in index]
    if len(known) < 4:
        return {n: free[k] for k, n in enumerate(names)}
    dst = np.array([anchors[names[k]] for k in known], dtype=float)
    turn, shift = fit_rigid(free[known], dst, proper=False)
    held = _solve_layout(names, rows, cols, rough, peers, index, free @ turn.T + shift, anchors)[0]
    return {n: held[k] for k, n in enumerate(names)}


def _solve_layout(
    names: list[str],
    rows: np.ndarray,
    cols: np.ndarray,
    rough: np.ndarray,
    peers: Sequence[Peer],
    index: dict[str, int],
    start: np.ndarray,
    anchors: Mapping[str, np.ndarray],
) -> tuple[np.ndarray, float]:
    """The layout from `start` and its robust error."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    loose = gtsam.noiseModel.Isotropic.Sigma(3, 1e4)  # keeps a frame without anchors regular
    held = gtsam.noiseModel.Isotropic.Sigma(3, 0.01)
    for k, n in enumerate(names):
        values.insert(k, start[k])
        if n in anchors:
            graph.add(gtsam.PriorFactorPoint3(k, np.asarray(anchors[n], float), held))
        else:
            graph.add(gtsam.PriorFactorPoint3(k, start[k], loose))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
    for i, j, r in zip(rows, cols, rough, strict=True):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, ROUGH_SPREAD * max(r, 0.1))
        graph.add(
            gtsam.RangeFactor3(int(i), int(j), r, gtsam.noiseModel.Robust.Create(huber, noise))
        )
    tight = gtsam.noiseModel.Robust.Create(
        huber, gtsam.noiseModel.Isotropic.Sigma(1, MEASURED_SIGMA_M)
    )
    for p in peers:
        if p.a in index and p.b in index and p.a != p.b:
            graph.add(gtsam.RangeFactor3(index[p.a], index[p.b], float(p.range), tight))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(COARSE_ITERATIONS)
    solved = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    xyz = np.array([solved.atPoint3(k) for k in range(len(names))], dtype=float)
    return xyz, float(graph.error(solved))


def _mds_start(
    names: list[str], rows: np.ndarray, cols: np.ndarray, rough: np.ndarray, draw: int
) -> np.ndarray:
    n = len(names)
    graph = coo_matrix(
        (np.r_[rough, rough], (np.r_[rows, cols], np.r_[cols, rows])), shape=(n, n)
    ).tocsr()
    rng = np.random.default_rng(draw)
    marks = np.sort(rng.choice(n, size=min(LANDMARKS, n), replace=False))
    far = dijkstra(graph, indices=marks)
    finite = np.isfinite(far)
    far[~finite] = np.max(far[finite]) if finite.any() else 1.0
    xyz = _landmark_mds(far, [int(m) for m in marks]) if n >= 4 else np.zeros((n, 3))
    return np.asarray(xyz, dtype=float)


def headings(
    layout: Mapping[str, np.ndarray],
    peers: Sequence[Peer],
    tilts: Mapping[str, gtsam.Rot3],
) -> Headings:
    """Each node's heading from the bearings it measured: the layout's direction to the
    other end less the bearing's azimuth, levelled by the node's tilt; the circular mean
    over its bearings, the one furthest off dropped where three or more disagree. The
    spread is the median absolute deviation of single bearings about their node's mean
    (nodes with two or more), as a σ; 10° where fewer than five deviations say."""
    samples: dict[str, list[float]] = {}
    for p in peers:
        if p.azimuth is None or p.elevation is None or p.a not in layout or p.b not in layout:
            continue
        d = np.asarray(layout[p.b]) - np.asarray(layout[p.a])
        if np.hypot(d[0], d[1]) < 1e-6:
            continue
        u = body_unit(p.azimuth, p.elevation)
        tilt = tilts.get(p.a)
        level = tilt.rotate(u) if tilt is not None else u
        samples.setdefault(p.a, []).append(
            float(np.arctan2(d[1], d[0]) - np.arctan2(level[1], level[0]))
        )
    yaw: dict[str, float] = {}
    deviations: list[float] = []
    for n, s in sorted(samples.items()):
        mean = _circular_mean(s)
        off = np.abs(_wrap(np.array(s) - mean))
        if len(s) >= 3 and np.max(off) > np.min(off):
            drop = int(np.argmax(off))
            mean = _circular_mean([v for k, v in enumerate(s) if k != drop])
        yaw[n] = mean
        if len(s) >= 2:
            deviations += list(np.abs(_wrap(np.array(s) - mean)))
    finite = [d for d in deviations if np.isfinite(d)]
    spread = 1.4826 * float(np.median(finite)) if len(finite) >= 5 else np.deg2rad(10.0)
    return Headings(yaw, max(spread, np.deg2rad(1.0)), {n: len(s) for n, s in samples.items()})


def predicted_views(
    candidates: Sequence[Candidate],
    layout: Mapping[str, np.ndarray],
    heads: Headings,
    tilts: Mapping[str, gtsam.Rot3],
    fov_rad: float = FOV_RAD,
) -> dict[tuple[str, str], bool]:
    """(a, b) -> whether a will see b: b's direction in a's frame (the layout's, turned
    by a's heading and tilt) inside the field of view by `VIEW_MARGIN_SIGMAS` of the
    heading's σ (the spread over the square root of its bearings, and one more spread for
    this direction's own layout error). An end without a heading sees nothing predicted."""
    out: dict[tuple[str, str], bool] = {}
    for c in candidates:
        for a, b in ((c.a, c.b), (c.b, c.a)):
            if c.angle_ok is not None:
                out[(a, b)] = bool(c.angle_ok)
                continue
            if a not in heads.yaw or a not in layout or b not in layout:
                out[(a, b)] = False
                continue
            d = np.asarray(layout[b]) - np.asarray(layout[a])
            turn = gtsam.Rot3.Yaw(heads.yaw[a])
            tilt = tilts.get(a)
            rot = turn.compose(tilt) if tilt is not None else turn
            body = rot.unrotate(d)
            off = float(np.arccos(np.clip(body[0] / max(np.linalg.norm(body), 1e-9), -1, 1)))
            sigma = heads.spread_rad * np.sqrt(1.0 + 1.0 / heads.bearings.get(a, 1))
            out[(a, b)] = off + VIEW_MARGIN_SIGMAS * sigma <= fov_rad
    return out


def _circular_mean(values: Sequence[float]) -> float:
    return float(np.angle(np.mean(np.exp(1j * np.asarray(values)))))


def _wrap(x: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * x))


def _pair(a: str, b: str) -> tuple[str, str]:
    u, v = sorted((a, b))
    return u, v
