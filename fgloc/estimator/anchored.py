"""The offline smoother of a node that ranges fixed anchors only: a drone or a person with a
tag among anchors, no UAV, no peers, no odometry (`fgloc smooth`; the graph is
`anchoredgraph.py`).

Such a node is a chain of positions, one per `anchored.step_s` of its ranges, joined by a
random walk, each range a native `RangeFactorWithTransformBias3D` on its state (GTSAM's
`Pose3`: the only 3-D state its range-with-bias factor takes; the rotations are unused and
held at identity). Three things the round-by-round tracker does not do:

1. **Range calibration in the graph** (`anchored.calibrate`): each link's range reads
   `distance + c`, `c = beta_anchor + gamma_node + epsilon_link`, priors of
   `anchored.bias_sigma_m` (an antenna delay: tens of centimetres) and
   `anchored.link_sigma_m` (its scale fitted), as a body's are (`bodies.py`). With anchors
   near one plane a common excess of the ranges is otherwise explained by moving out of the
   plane: heights a metre off, reported as certain.
2. **The mirror through the anchors' plane, carried.** The graph is solved from a start on
   each side of the anchors' best-fitting plane. Where both solutions fit the ranges (the
   anchors in one plane: exactly), the one the data favour less keeps the probability
   `1 / (1 + exp(dC))`, dC the difference of the solutions' costs (the negative
   log-likelihood ratio); the node is `ambiguous` while that is above AMBIGUOUS_P, and its
   covariance then holds the other solution too (each state's difference to it, as an outer
   product, added). Solutions within the ranges' sigma of each other are one (anchors out
   of any plane).
3. **A region's heights are a constraint** in the graph, on either hypothesis, after the
   calibration: a `region` with `inside: true` that applies to the node bounds its height
   by `z_min` / `z_max`; each state past a bound is held at it by a prior
   (`anchored.bound_sigma_m`), an active set solved until no state changes side. A
   hypothesis the bounds push far from its ranges costs more, and loses: `decided_by`
   `region`; where the ranges alone decide, `ranges`.

Then, on the chosen solution, as for bodies: the sigmas' scales (motion, range, link bias)
by variance components (`batch.noise_scales`), marginals every `batch.covariance_every_s`
scaled by the variance factor and the range errors' persistence (`correlation.py`), and
long logs in spans of `anchored.chunk_s`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import gtsam
import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Body, Estimate, Range, Record, Region, Truth, mat3, vec3
from fgloc.core.results import NodeStatus
from fgloc.core.timebase import elapsed_reaches, nearest_index
from fgloc.estimator.anchoredgraph import (
    NOISE_GROUPS,
    PointRows,
    fit_noise_scales,
    plane_of,
    points_of,
    range_residuals,
    solve_bounded,
    start_points,
)
from fgloc.estimator.anchoredmirror import (
    Hypothesis,
    bounded,
    free_solution,
    mirror_report,
)
from fgloc.estimator.bodies import BodyResult
from fgloc.estimator.bodygraph import a_key, c_key, t_key, x_key
from fgloc.estimator.bodyresults import bias_entry
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.spans import state_spans, states_of
from fgloc.estimator.variance import marginal_covariances, noise_report, variance_factor

MIN_RANGES_PER_LINK = 10  # fewer, and a bias per link is not worth solving for
LINE_SIGMAS = 3.0  # anchors closer than this many range sigmas to one line stand on it
PASSIVE = (Anchor, Range, Truth, Estimate, Region, Body)  # records naming no node's measurement


def anchored_nodes(records: Sequence[Record], anchors: set[str]) -> set[str]:
    """The nodes whose every measurement is a range to an anchor: not anchors, never ranged
    from another node, named by no other measurement (a fix, odometry, a TDoA, a peer)."""
    ranged: set[str] = set()
    other: set[str] = set()
    for r in records:
        if isinstance(r, Range):
            for node, peer in ((r.a, r.b), (r.b, r.a)):
                if node in anchors:
                    continue
                (ranged if peer in anchors else other).add(node)
        elif not isinstance(r, PASSIVE):
            for name in ("id", "a", "b", "tag", "camera", "track"):
                value = getattr(r, name, None)
                if isinstance(value, str):
                    other.add(value)
    return ranged - other - anchors


def smooth_anchored(
    records: Sequence[Record], config: EstimatorConfig, counts: Counter[str]
) -> tuple[list[Record], list[BodyResult]]:
    """Every node that ranges anchors only, smoothed whole; returns the records left for the
    other estimators and the nodes' results.

    A node stays with the round-by-round smoother (its ranges in the records returned, the
    reason counted) when its data cannot determine its links' biases: fewer than
    MIN_RANGES_PER_LINK ranges a link it ranges (a node heard a few times: an unknown or
    corrupt ID), or, solved, no link's bias determined (a node standing still: a bias per
    link and its position trade off freely, and only their priors hold them)."""
    anchors: dict[str, np.ndarray] = {}
    for r in records:
        if isinstance(r, Anchor):
            anchors.setdefault(r.id, np.asarray(r.xyz, float))
    nodes = anchored_nodes(records, set(anchors)) if config.anchored.enabled else set()
    if not nodes:
        return list(records), []
    ranges: dict[str, list[Range]] = {n: [] for n in nodes}
    for r in records:
        if isinstance(r, Range) and (r.a in nodes or r.b in nodes):
            ranges[r.a if r.a in nodes else r.b].append(r)
    regions = [r for r in records if isinstance(r, Region)]
    results, kept = [], set()
    for node in sorted(nodes):
        links = {r.a if r.b == node else r.b for r in ranges[node]}
        if len(ranges[node]) < MIN_RANGES_PER_LINK * max(len(links), 3):
            counts["anchors only, too few ranges for its biases: smoothed round by round"] += 1
            continue
        result = smooth_point(node, ranges[node], anchors, height_bounds(regions, node), config)
        if result.estimates and not _determined(result):
            counts["anchors only, no bias determined (still?): smoothed round by round"] += 1
            continue
        counts.update(result.counts)
        results.append(result)
        kept.add(node)
    rest = [r for r in records if not (isinstance(r, Range) and (r.a in kept or r.b in kept))]
    return rest, results


def _determined(result: BodyResult) -> bool:
    """Whether the data told more than its prior of any link's bias (or calibration is
    off: nothing to tell)."""
    report = result.status.calibration.get("range_bias")
    if not isinstance(report, dict):
        return True
    links = report.get("links", {})
    return any(isinstance(v, dict) and v.get("determined") for v in links.values())


def height_bounds(regions: Sequence[Region], node: str) -> tuple[float | None, float | None]:
    """The heights the node is inside of: the highest `z_min` and the lowest `z_max` of the
    `inside` regions that apply to it."""
    lo: float | None = None
    hi: float | None = None
    for r in regions:
        if not r.inside or (r.applies_to is not None and node not in r.applies_to):
            continue
        if r.z_min is not None:
            lo = r.z_min if lo is None else max(lo, r.z_min)
        if r.z_max is not None:
            hi = r.z_max if hi is None else min(hi, r.z_max)
    return lo, hi


def smooth_point(
    node: str,
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    z_bounds: tuple[float | None, float | None],
    config: EstimatorConfig,
) -> BodyResult:
    """The node's positions from its ranges to anchors, solved whole or in spans."""
    counts: Counter[str] = Counter()
    status = NodeStatus(node, "pending")
    rows = rows_of(ranges, world_anchors, config, counts)
    status.measurements = 0 if rows is None else len(rows.r)
    if rows is None or len(rows.r) < 4 or len(rows.used_anchors) < 3:
        status.reason = "not localisable: fewer than 4 ranges to 3 anchors"
        return BodyResult([], status, counts)
    status.first_t, status.last_t = float(rows.times[0]), float(rows.times[-1])
    estimates: list[Estimate] = []
    spans = state_spans(rows.times, config.anchored.chunk_s, config.anchored.overlap_s)
    for span in spans:
        part = rows.between(span.start_s, span.end_s)
        if len(part.r) < 4 or len(part.used_anchors) < 3:
            continue
        solved = _solve(node, part, z_bounds, config, counts, status)
        estimates += [e for e in solved if span.keep_from_s <= e.t < span.keep_to_s]
    if len(spans) > 1:
        status.calibration["spans"] = {
            "count": len(spans),
            "span_s": config.anchored.chunk_s,
            "reported": "the last span's calibration and mirror",
        }
    status.state = "tracking"
    status.reason = "smoothed from its ranges to anchors (biases and the mirror estimated)"
    counts["used: range (anchors only)"] += len(rows.r)
    return BodyResult(estimates, status, counts)


def rows_of(
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
    counts: Counter[str],
) -> PointRows | None:
    """The node's ranges to anchors as arrays, in time order (None if there are none)."""
    anchors = sorted(world_anchors)
    index = {a: i for i, a in enumerate(anchors)}
    picked = []
    for r in ranges:
        j = index.get(r.a, index.get(r.b))
        if j is None:  # not a range to an anchor (smooth_anchored takes only those)
            continue
        sigma = config.range.sigma_of(r.sigma)
        picked.append((r.t, float(j), r.range, sigma))
    if not picked:
        return None
    arr = np.array(sorted(picked))
    unique = np.unique(arr[:, :3], axis=0, return_index=True)[1]
    if len(unique) < len(arr):
        counts["unused: range repeated (same time, link and value)"] += len(arr) - len(unique)
        arr = arr[np.sort(unique)]
    pose, times = states_of(arr[:, 0], config.anchored.step_s)
    xyz = np.array([world_anchors[a] for a in anchors], dtype=float)
    return PointRows(
        times, arr[:, 0], pose, arr[:, 1].astype(int), arr[:, 2], arr[:, 3], anchors, xyz
    )


def _solve(
    node: str,
    rows: PointRows,
    z_bounds: tuple[float | None, float | None],
    config: EstimatorConfig,
    counts: Counter[str],
    status: NodeStatus,
) -> list[Estimate]:
    """One span: a solution on one side of the anchors' plane (Huber; the scales; the NLOS
    mixture at those scales; the scales again at its weights; the mixture again), its
    reflection through the plane solved at the same scales, both with the bounds; the
    decision, marginals and estimates; its calibration and mirror into `status`.

    The scales come before the mixture: at the declared sigmas (a loose motion model) a
    common bias and the height trade off along a long valley of the cost, and the mixture's
    weights, fitted there, settle in a wrong minimum of it (typical, seed 1: 0.8 m against
    0.13 m with the scales first)."""
    n = len(rows.times)
    plane = plane_of(rows.anchor_xyz[rows.used_anchors])
    scales = np.ones(len(NOISE_GROUPS))
    unbounded: tuple[float | None, float | None] = (None, None)
    _, values, _, _ = solve_bounded(
        rows, start_points(rows, plane, 1.0, counts), config, scales, unbounded
    )
    fit_scales = config.batch.noise_scales
    if fit_scales:
        _, values, scales, _ = fit_noise_scales(rows, values, config, {}, counts)
    first = free_solution(rows, points_of(values, n), config, scales, values)
    if fit_scales:
        _, values, scales, found = fit_noise_scales(
            rows, first.values, config, {}, counts, first.weights
        )
        status.calibration["noise_scale"] = noise_report(NOISE_GROUPS, scales, found)
        first = free_solution(rows, points_of(values, n), config, scales, values, first.weights)
    mirrored = free_solution(
        rows, plane.reflect(first.points(n)), config, scales, first.values, first.weights
    )
    hyps = sorted(
        (bounded(h, rows, config, scales, z_bounds) for h in (first, mirrored)),
        key=lambda h: h.cost,
    )
    best, other = hyps
    p_best, p_other = best.points(n), other.points(n)
    same_m = float(np.median(rows.sigma) * scales[1])
    one = float(np.sqrt(np.mean(np.sum((p_best - p_other) ** 2, axis=1)))) < same_m
    mirror = mirror_report(plane, best, other, p_best, p_other, one, z_bounds)
    status.mirror = mirror
    status.ambiguous = bool(mirror["ambiguous"])
    if best.mixture is not None:
        status.calibration["nlos"] = {
            "share": round(best.mixture.share, 4),
            "mean_excess_m": round(best.mixture.mean_excess_m, 3),
            "ranges_nlos": round(float(best.mixture.p_nlos.sum()), 1),
        }
    covs, biases = _marginals(rows, best, config)
    if config.anchored.calibrate:
        status.calibration["range_bias"] = _bias_report(node, rows, best.values, biases, config)
    inflation = _persistence(node, rows, best.values, config, float(scales[1]))
    spread = None if one or not status.ambiguous else p_other - p_best
    circle = _circle(rows, p_best, float(np.median(rows.sigma) * scales[1]))
    if circle is not None:  # anchors on a line: where about it, the ranges cannot say
        status.ambiguous = True
        status.undetermined = [round(float(v), 4) for v in circle[0]]
        status.undetermined_sigma_m = round(float(np.median(np.sqrt(circle[1]))), 3)
        mirror["line"] = "the anchors stand on a line: a circle about it is left open"
    lo, hi = z_bounds  # states the active set did not reach in its rounds: onto the bound
    p_best[:, 2] = np.clip(
        p_best[:, 2], -np.inf if lo is None else lo, np.inf if hi is None else hi
    )
    return _estimates(node, rows, p_best, covs, inflation, spread, circle)


def _circle(
    rows: PointRows, points: np.ndarray, sigma_m: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Where the anchors stand on a line (their rms distance from their best-fitting line
    under LINE_SIGMAS range sigmas: the ranges cannot tell where on a circle about it the
    node is), the line's direction and each state's squared distance from it; else None."""
    xyz = rows.anchor_xyz[rows.used_anchors]
    centre = xyz.mean(axis=0)
    _, _, vt = np.linalg.svd(xyz - centre)
    u = vt[0]
    off = (xyz - centre) - np.outer((xyz - centre) @ u, u)
    if float(np.sqrt(np.mean(np.sum(off**2, axis=1)))) >= LINE_SIGMAS * sigma_m:
        return None
    rel = points - centre
    perp = rel - np.outer(rel @ u, u)
    return u, np.sum(perp**2, axis=1)


def _marginals(
    rows: PointRows, best: Hypothesis, config: EstimatorConfig
) -> tuple[list[np.ndarray] | None, dict[int, float]]:
    """The positions' covariances (every `batch.covariance_every_s`, the nearest for the
    rest; None without `batch.covariance`) and the biases' variances."""
    bias_keys: list[int] = []
    if config.anchored.calibrate:
        bias_keys = [t_key(0)] + [k(j) for j in rows.used_anchors for k in (a_key, c_key)]
    picked: list[int] = []
    if config.batch.covariance:
        for i, t in enumerate(rows.times.tolist()):
            if not picked or elapsed_reaches(
                float(rows.times[picked[-1]]), t, config.batch.covariance_every_s
            ):
                picked.append(i)
    if not bias_keys and not picked:
        return None, {}
    try:
        blocks = marginal_covariances(
            best.graph, best.values, bias_keys + [x_key(i) for i in picked], chain=True
        )
    except RuntimeError:
        return None, {}
    if not all(np.all(np.isfinite(b)) and np.all(np.diag(b) > 0.0) for b in blocks):
        return None, {}  # a system too ill-conditioned for its marginals (a node 10 km off)
    biases = {k: float(b[0, 0]) for k, b in zip(bias_keys, blocks, strict=False)}
    if not picked:
        return None, biases
    factor = variance_factor(best.graph, best.values)
    covs = [factor * b[3:, 3:] for b in blocks[len(bias_keys) :]]  # Pose3: rotation first
    at = nearest_index(rows.times[picked], rows.times)
    return [covs[j] for j in at], biases


def _bias_report(
    node: str,
    rows: PointRows,
    values: gtsam.Values,
    variances: dict[int, float],
    config: EstimatorConfig,
) -> dict[str, object]:
    """status.json's `calibration.range_bias`, as a body's: each link's bias, its sigma and
    whether the data told more than its prior; the anchors' and the node's shares never
    determined (the ranges give each link's sum)."""
    cfg = config.anchored

    def entry(key: int, prior_var: float | None) -> dict[str, float | bool | None]:
        return bias_entry(values, key, variances.get(key), prior_var)

    link_prior = 2 * cfg.bias_sigma_m**2 + cfg.link_sigma_m**2
    return {
        "split": "an anchor's and the node's share of a link's bias: under their priors only",
        "anchors": {rows.anchors[j]: entry(a_key(j), None) for j in rows.used_anchors},
        "tags": {node: entry(t_key(0), None)},
        "links": {
            f"{node}-{rows.anchors[j]}": entry(c_key(j), link_prior) for j in rows.used_anchors
        },
    }


def _persistence(
    node: str, rows: PointRows, values: gtsam.Values, config: EstimatorConfig, scale: float
) -> float:
    """The AR(1) factor of the residuals at the solution, per link (`correlation.py`)."""
    residual = range_residuals(rows, values, config.anchored.calibrate)
    correlation = ResidualCorrelation(config.range.kernel_k)
    for j, r, s in zip(
        rows.anchor.tolist(), residual.tolist(), (rows.sigma * scale).tolist(), strict=True
    ):
        correlation.observe(node, rows.anchors[j], r, s)
    return correlation.variance_factor(node)


def _estimates(
    node: str,
    rows: PointRows,
    points: np.ndarray,
    covs: list[np.ndarray] | None,
    inflation: float,
    spread: np.ndarray | None,
    circle: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Estimate]:
    out = []
    across = None if circle is None else np.eye(3) - np.outer(circle[0], circle[0])
    for i, t in enumerate(rows.times.tolist()):
        cov = None
        if covs is not None:
            c = inflation * covs[i]
            if spread is not None:  # the mirror not ruled out: the covariance holds it too
                c = c + np.outer(spread[i], spread[i])
            if circle is not None and across is not None:  # ... the circle about the line
                c = c + circle[1][i] * across
            cov = mat3(c)
        out.append(Estimate(t=t, id=node, xyz=vec3(points[i]), cov=cov))
    return out
