"""The offline smoother of a rigid body with several tags: one planar pose per step, solved whole.

A `body` record puts a tag on a rigid body at an offset in the body's frame. A body's tags
range the anchors; a tag alone is a point, but three tags at known offsets carry the body's
heading, from the ranges alone. Here a body is a chain of GTSAM `Pose2` states, one per
`body.step_s` of its ranges (a range takes the nearest), joined by a random walk
(`BetweenFactorPose2` of zero motion, sigma growing with the root of the time between them),
each range a native `RangeFactorWithTransform[Bias]2D` on the pose through its tag's offset.

Range calibration, in the graph (`body.calibrate`): a tag's range to an anchor reads
`distance + c` with one bias `c` per link (tag, anchor), and

    c = beta_anchor + gamma_tag + epsilon_link,

the anchor's and the tag's antenna delays (priors of `body.bias_sigma_m`, the hardware's
tens of centimetres) and what the link has beyond them (prior `body.link_sigma_m`, its scale
fitted). None is switched on or off: each is an unknown with its prior, and the data decide
how far it moves; the report says, per unknown, whether the data told more than its prior
(`determined`: the posterior variance less than half the prior's).

1. Start: each tag's position per pose by linear least squares on its squared ranges, the
   pose from the tags by a 2-D Procrustes fit, a running median over 11 poses, and poses
   with too few tags taken from their neighbours; all vectorised.
2. Levenberg-Marquardt solves the whole graph (Huber kernels on the ranges).
3. The sigmas' scales, one per group (motion translation, motion heading, range, link bias),
   fitted by variance components (`variance.py`, with `batch.noise_scales`), the graph
   solved again at each round's scales until they settle.
4. Marginals every `batch.covariance_every_s` (the nearest for the rest), scaled by the
   variance factor and by the persistence of the range errors in time (`correlation.py`).

Planar: the body moves at its records' `z`, else the anchors' mean height. A range is
taken as the horizontal distance (sqrt(r^2 - dz^2), dz the anchor's height above the body);
its bias is added to that, which differs from adding it to the slant range by a factor
r / sqrt(r^2 - dz^2) (0.3 % at dz = 0.08 m, r = 1 m).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Body, Estimate, Range, Record, Truth, mat3, vec3
from fgloc.core.results import NodeStatus
from fgloc.core.timebase import elapsed_reaches, nearest_index
from fgloc.estimator.bodygraph import (
    NOISE_GROUPS,
    BodyRows,
    a_key,
    body_graph,
    c_key,
    fit_noise_scales,
    solve,
    start_poses,
    t_key,
    x_key,
)
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.variance import marginal_covariances, noise_report

UNKNOWN_VAR_M2 = 1e6  # a height that is not known
DECLARED_VAR_M2 = 1e-6  # a height the records give


@dataclass
class BodyTags:
    """A body's tags and their offsets (m, body frame), and its height where declared."""

    body_id: str
    offsets: dict[str, np.ndarray] = field(default_factory=dict)
    z: float | None = None


def bodies_of(records: Sequence[object], counts: Counter[str]) -> dict[str, BodyTags]:
    """The bodies the `body` records declare. A tag declared twice keeps its first record (the
    others counted); so does a body given two heights."""
    out: dict[str, BodyTags] = {}
    owner: dict[str, str] = {}
    for r in records:
        if not isinstance(r, Body):
            continue
        if r.tag == r.id or r.tag in out:
            counts["unused: body record naming a body as its tag"] += 1
            continue
        if r.tag in owner:
            counts["unused: body record of a tag already on a body"] += 1
            continue
        body = out.setdefault(r.id, BodyTags(r.id))
        owner[r.tag] = r.id
        body.offsets[r.tag] = np.asarray(r.offset, dtype=float)
        if r.z is not None:
            if body.z is None:
                body.z = float(r.z)
            elif abs(body.z - r.z) > 1e-9:
                counts["body height given twice: the first kept"] += 1
    for body_id in list(out):
        if body_id in owner:  # a body that is itself someone's tag
            del out[body_id]
            counts["unused: body that is another body's tag"] += 1
    return out


@dataclass
class BodyResult:
    estimates: list[Estimate]
    status: NodeStatus
    counts: Counter[str] = field(default_factory=Counter)


def smooth_body(
    body: BodyTags,
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
) -> BodyResult:
    """The body's poses from its tags' ranges to anchors, solved whole."""
    counts: Counter[str] = Counter()
    status = NodeStatus(body.body_id, "pending")
    rows, z_m = rows_of(body, ranges, world_anchors, config, counts)
    status.measurements = 0 if rows is None else len(rows.h)
    if rows is None or len(rows.h) < 4 or len(set(rows.anchor.tolist())) < 2:
        status.reason = "not localisable: fewer than 4 ranges to 2 anchors from its tags"
        return BodyResult([], status, counts)
    status.first_t = float(rows.times[0])
    poses = start_poses(rows, counts)
    scales = np.ones(len(NOISE_GROUPS))
    graph, values, _ = body_graph(rows, poses, config, scales)
    values = solve(graph, values, len(rows.times))
    if config.batch.noise_scales:
        graph, values, scales, found = fit_noise_scales(rows, values, config, counts)
        status.calibration["noise_scale"] = noise_report(NOISE_GROUPS, scales, found)
    covs = _marginals(rows, graph, values, config)
    if config.body.calibrate:
        status.calibration["range_bias"] = _bias_report(rows, values, covs, config)
    persistence = _persistence(body.body_id, rows, values, config, float(scales[2]))
    estimates = _estimates(body, rows, values, covs, z_m, persistence)
    status.state, status.reason = "tracking", "smoothed as a rigid body (its tags' ranges)"
    status.last_t = float(rows.times[-1])
    counts["used: range (rigid body)"] += len(rows.h)
    return BodyResult(estimates, status, counts)


# -- the ranges --------------------------------------------------------------------------------


def rows_of(
    body: BodyTags,
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
    counts: Counter[str],
) -> tuple[BodyRows | None, float]:
    """The body's ranges to anchors as arrays (None if there are none), and the height the
    body moves at; ranges from its tags to other nodes are counted."""
    tags = sorted(body.offsets)
    anchors = sorted(world_anchors)
    z_m = (
        body.z
        if body.z is not None
        else float(np.mean([p[2] for p in world_anchors.values()]) if world_anchors else 0.0)
    )
    tag_index = {t: i for i, t in enumerate(tags)}
    anchor_index = {a: i for i, a in enumerate(anchors)}
    picked: list[tuple[float, int, int, float, float]] = []
    for r in ranges:
        if r.a in tag_index and r.b in anchor_index:
            tag, anchor = r.a, r.b
        elif r.b in tag_index and r.a in anchor_index:
            tag, anchor = r.b, r.a
        else:
            counts["unused: range from a body's tag to a node that is not an anchor"] += 1
            continue
        sigma = float(
            np.hypot(
                max(r.sigma or config.range.sigma_m, config.range.sigma_floor_m),
                config.range.extra_sigma_m,
            )
        )
        picked.append((r.t, tag_index[tag], anchor_index[anchor], r.range, sigma))
    if not picked or not anchors:
        return None, z_m
    arr = np.array(sorted(picked, key=lambda p: p[0]))
    t = arr[:, 0]
    pose, times = _pose_of(t, config.body.step_s)
    anchor_of = arr[:, 2].astype(int)
    anchor_z = np.array([world_anchors[a][2] for a in anchors])[anchor_of]
    slant = arr[:, 3]
    h = np.sqrt(np.maximum(slant**2 - (anchor_z - z_m) ** 2, 0.0))
    # the horizontal range's sigma, to 0.1 % (ranges of one declared sigma share a model)
    sigma_h = arr[:, 4] * np.round(np.minimum(slant / np.maximum(h, 1e-9), 10.0), 3)
    offsets = np.array([body.offsets[k][:2] for k in tags])
    anchor_xy = np.array([world_anchors[a][:2] for a in anchors], dtype=float)
    rows = BodyRows(
        times,
        t,
        pose,
        arr[:, 1].astype(int),
        anchor_of,
        h,
        sigma_h,
        tags,
        anchors,
        offsets,
        anchor_xy,
    )
    return rows, z_m


def _pose_of(t: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Each sorted time's pose index (a new pose once `step_s` has passed since the current
    one's first range), and the poses' times (their ranges' mean)."""
    pose = np.zeros(len(t), dtype=int)
    start, k = t[0], 0
    for i in range(1, len(t)):  # sequential by nature; one comparison a range
        if elapsed_reaches(start, float(t[i]), step_s):
            start, k = t[i], k + 1
        pose[i] = k
    sums = np.bincount(pose, t)
    return pose, sums / np.bincount(pose)


# -- results -----------------------------------------------------------------------------------


@dataclass
class _Covariances:
    poses: list[np.ndarray] | None  # 3x3 (x, y, heading), world frame, every pose
    biases: dict[int, float]  # key -> marginal variance


def _marginals(
    rows: BodyRows, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, config: EstimatorConfig
) -> _Covariances:
    """The biases' marginal variances (with `body.calibrate`), and the poses' covariances every
    `batch.covariance_every_s` (with `batch.covariance`), the nearest for the others."""
    bias_keys = []
    if config.body.calibrate:
        bias_keys = [a_key(j) for j in range(len(rows.anchors))]
        bias_keys += [t_key(k) for k in range(len(rows.tags))]
        bias_keys += [c_key(link) for link in sorted(set(rows.links.tolist()))]
    picked: list[int] = []
    if config.batch.covariance:
        for i, t in enumerate(rows.times):
            if not picked or elapsed_reaches(
                float(rows.times[picked[-1]]), float(t), config.batch.covariance_every_s
            ):
                picked.append(i)
    if not bias_keys and not picked:
        return _Covariances(None, {})
    try:
        blocks = marginal_covariances(
            graph, values, bias_keys + [x_key(i) for i in picked], chain=True
        )
    except RuntimeError:  # an indeterminate system: estimates without covariances
        return _Covariances(None, {})
    biases = {key: float(b[0, 0]) for key, b in zip(bias_keys, blocks, strict=False)}
    if not picked:
        return _Covariances(None, biases)
    factor = _variance_factor(graph, values)
    covs = []
    for i, local in zip(picked, blocks[len(bias_keys) :], strict=True):
        theta = values.atPose2(x_key(i)).theta()
        rot = np.eye(3)
        c, s = math.cos(theta), math.sin(theta)
        rot[:2, :2] = [[c, -s], [s, c]]  # Pose2 marginals are in the body frame
        covs.append(factor * (rot @ local @ rot.T))
    at = nearest_index(rows.times[picked], rows.times)
    return _Covariances([covs[j] for j in at], biases)


def _variance_factor(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """The a-posteriori variance factor: twice the cost per degree of freedom, at least 1."""
    n_rows = sum(graph.at(i).dim() for i in range(graph.size()) if graph.exists(i))
    dof = max(n_rows - values.dim(), 1)
    return max(2.0 * graph.error(values) / dof, 1.0)


def _bias_report(
    rows: BodyRows, values: gtsam.Values, covs: _Covariances, config: EstimatorConfig
) -> dict[str, object]:
    """status.json's `calibration.range_bias`: each anchor's and tag's bias and each link's,
    with sigmas, and whether the data told more of it than its prior."""
    prior_var = config.body.bias_sigma_m**2

    def entry(key: int, prior: float) -> dict[str, float | bool | None]:
        var = covs.biases.get(key)
        return {
            "bias_m": round(values.atDouble(key), 4),
            "sigma_m": None if var is None else round(math.sqrt(var), 4),
            "determined": var is not None and var < 0.5 * prior,
        }

    n_anchors = len(rows.anchors)
    link_prior = prior_var * 2 + config.body.link_sigma_m**2
    return {
        "anchors": {a: entry(a_key(j), prior_var) for j, a in enumerate(rows.anchors)},
        "tags": {t: entry(t_key(k), prior_var) for k, t in enumerate(rows.tags)},
        "links": {
            f"{rows.tags[link // n_anchors]}-{rows.anchors[link % n_anchors]}": entry(
                c_key(link), link_prior
            )
            for link in sorted(set(rows.links.tolist()))
        },
    }


def _persistence(
    body_id: str, rows: BodyRows, values: gtsam.Values, config: EstimatorConfig, sigma_scale: float
) -> float:
    """How much the range errors' persistence in time inflates the body's covariance: the
    AR(1) factor of its residuals at the solution, per link (`correlation.py`)."""
    residual = _residuals(rows, values, config.body.calibrate)
    correlation = ResidualCorrelation(config.range.kernel_k)
    for k, j, r, s in zip(
        rows.tag.tolist(),
        rows.anchor.tolist(),
        residual.tolist(),
        (rows.sigma * sigma_scale).tolist(),
        strict=True,
    ):
        correlation.observe(body_id, f"{rows.tags[k]}|{rows.anchors[j]}", r, s)
    return correlation.variance_factor(body_id)


def _residuals(rows: BodyRows, values: gtsam.Values, calibrated: bool) -> np.ndarray:
    """Each range's residual at the solution (m, measured minus predicted)."""
    n = len(rows.times)
    p = np.array(
        [
            [
                values.atPose2(x_key(i)).x(),
                values.atPose2(x_key(i)).y(),
                values.atPose2(x_key(i)).theta(),
            ]
            for i in range(n)
        ]
    )
    th = p[rows.pose, 2]
    o = rows.offsets[rows.tag]
    tag_xy = p[rows.pose, :2] + np.column_stack(
        [np.cos(th) * o[:, 0] - np.sin(th) * o[:, 1], np.sin(th) * o[:, 0] + np.cos(th) * o[:, 1]]
    )
    dist = np.linalg.norm(tag_xy - rows.anchor_xy[rows.anchor], axis=1)
    if calibrated:
        bias = {link: values.atDouble(c_key(link)) for link in set(rows.links.tolist())}
        dist = dist + np.array([bias[link] for link in rows.links.tolist()])
    return rows.h - dist


def _estimates(
    body: BodyTags,
    rows: BodyRows,
    values: gtsam.Values,
    covs: _Covariances,
    z_m: float,
    persistence: float,
) -> list[Estimate]:
    out = []
    z_var = DECLARED_VAR_M2 if body.z is not None else UNKNOWN_VAR_M2
    for i, t in enumerate(rows.times):
        pose = values.atPose2(x_key(i))
        cov = None
        if covs.poses is not None:
            c = np.zeros((3, 3))
            c[:2, :2] = persistence * covs.poses[i][:2, :2]
            c[2, 2] = z_var
            cov = mat3(c)
        out.append(
            Estimate(
                t=float(t),
                id=body.body_id,
                xyz=vec3(np.array([pose.x(), pose.y(), z_m])),
                cov=cov,
                yaw=float(pose.theta()),
            )
        )
    return out


def smooth_bodies(
    records: Sequence[Record], config: EstimatorConfig, counts: Counter[str]
) -> tuple[list[Record], list[BodyResult]]:
    """Every body the records declare, smoothed from its tags' ranges to anchors; returns the
    records left for the other estimators and the bodies' results. A tag's other records are
    counted unused; `body` records are taken."""
    bodies = bodies_of(records, counts)
    if not bodies:
        return [r for r in records if not isinstance(r, Body)], []
    anchors: dict[str, np.ndarray] = {}
    for r in records:
        if isinstance(r, Anchor):
            anchors.setdefault(r.id, np.asarray(r.xyz, float))
    tag_body = {tag: b.body_id for b in bodies.values() for tag in b.offsets}
    ranges: dict[str, list[Range]] = {b: [] for b in bodies}
    rest: list[Record] = []
    for r in records:
        if isinstance(r, Body):
            counts["used: body record"] += 1
        elif isinstance(r, Range) and (r.a in tag_body or r.b in tag_body):
            ranges[tag_body.get(r.a) or tag_body[r.b]].append(r)
        elif getattr(r, "id", None) in tag_body and not isinstance(r, Anchor | Truth | Estimate):
            counts[f"unused: {type(r).__name__.lower()} of a body's tag"] += 1
        else:
            rest.append(r)
    results = []
    for body_id in sorted(bodies):
        result = smooth_body(bodies[body_id], ranges[body_id], anchors, config)
        counts.update(result.counts)
        results.append(result)
    return rest, results
