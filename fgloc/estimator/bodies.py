"""The offline smoother of a rigid body with several tags: one planar pose per step, solved whole
(in spans of `body.chunk_s` where the log is longer; the online tracker is `bodytrack.py`).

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
how far it moves; the report says, per link, whether the data told more than its prior
(`determined`: the posterior variance less than half the prior's). The ranges give each
link's sum only: an anchor's and a tag's shares are reported as not determined.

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

from collections import Counter
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Body, Estimate, Range, Record, Truth
from fgloc.core.results import NodeStatus
from fgloc.estimator.bodygraph import (
    NOISE_GROUPS,
    BodyRows,
    BodyTags,
    body_graph,
    fit_noise_scales,
    solve,
    start_poses,
)
from fgloc.estimator.bodyresults import bias_report, estimates_of, marginals, persistence
from fgloc.estimator.spans import state_spans, states_of
from fgloc.estimator.variance import noise_report

HEADING_NOTE = "not determined: the body's tags are at one point (no yaw reported)"
MIN_HORIZONTAL_M = 1e-3  # a range this little longer than its height difference: unused


def bodies_of(
    records: Sequence[object], counts: Counter[str], anchors: frozenset[str] = frozenset()
) -> dict[str, BodyTags]:
    """The bodies the `body` records declare. A tag declared twice keeps its first record (the
    others counted); so does a body given two heights. A body or a tag with an anchor's ID
    is counted and not declared."""
    out: dict[str, BodyTags] = {}
    owner: dict[str, str] = {}
    for r in records:
        if not isinstance(r, Body):
            continue
        if r.id in anchors or r.tag in anchors:
            counts["unused: body record naming an anchor as a body or a tag"] += 1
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
    """The body's poses from its tags' ranges to anchors, solved whole, or in spans of
    `body.chunk_s` (each with `body.overlap_s` of data either side, its estimates those of its
    own span) where the log is longer: the cost of a solve and of its marginals grows faster
    than the log."""
    counts: Counter[str] = Counter()
    status = NodeStatus(body.body_id, "pending")
    rows, z_m = rows_of(body, ranges, world_anchors, config, counts)
    status.measurements = 0 if rows is None else len(rows.h)
    if rows is None or len(rows.h) < 4 or len(set(rows.anchor.tolist())) < 2:
        status.reason = "not localisable: fewer than 4 ranges to 2 anchors from its tags"
        return BodyResult([], status, counts)
    status.first_t = float(rows.times[0])
    estimates: list[Estimate] = []
    spans = state_spans(rows.times, config.body.chunk_s, config.body.overlap_s)
    for span in spans:
        part = rows.between(span.start_s, span.end_s)
        if len(part.h) < 4:
            continue
        solved = _solve(body, part, z_m, config, counts, status)
        estimates += [e for e in solved if span.keep_from_s <= e.t < span.keep_to_s]
    if len(spans) > 1:
        status.calibration["spans"] = {
            "count": len(spans),
            "span_s": config.body.chunk_s,
            "reported": "the last span's calibration",
        }
    if not body.heading_determined:
        status.checks["heading"] = {"found": HEADING_NOTE}
    status.state, status.reason = "tracking", "smoothed as a rigid body (its tags' ranges)"
    status.last_t = float(rows.times[-1])
    counts["used: range (rigid body)"] += len(rows.h)
    return BodyResult(estimates, status, counts)


def _solve(
    body: BodyTags,
    rows: BodyRows,
    z_m: float,
    config: EstimatorConfig,
    counts: Counter[str],
    status: NodeStatus,
) -> list[Estimate]:
    """One span's graph: start, solve, sigma scales, marginals; its calibration into
    `status`."""
    poses = start_poses(rows, counts)
    scales = np.ones(len(NOISE_GROUPS))
    graph, values, _ = body_graph(rows, poses, config, scales)
    values = solve(graph, values, len(rows.times))
    if config.batch.noise_scales:
        graph, values, scales, found = fit_noise_scales(rows, values, config, counts)
        status.calibration["noise_scale"] = noise_report(NOISE_GROUPS, scales, found)
    covs = marginals(rows, graph, values, config)
    if config.body.calibrate:
        status.calibration["range_bias"] = bias_report(rows, values, covs, config)
    inflation = persistence(body.body_id, rows, values, config, float(scales[2]))
    return estimates_of(body, rows, values, covs, z_m, inflation)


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
        sigma = config.range.sigma_of(r.sigma)
        picked.append((r.t, tag_index[tag], anchor_index[anchor], r.range, sigma))
    if not picked or not anchors:
        return None, z_m
    arr = np.array(sorted(picked, key=lambda p: p[0]))
    unique = np.unique(arr[:, :4], axis=0, return_index=True)[1]
    if len(unique) < len(arr):  # the same range twice (a log that repeats itself)
        counts["unused: range repeated (same time, link and value)"] += len(arr) - len(unique)
        arr = arr[np.sort(unique)]
    anchor_z = np.array([world_anchors[a][2] for a in anchors])[arr[:, 2].astype(int)]
    dz = anchor_z - z_m
    flat = arr[:, 3] > np.abs(dz) + MIN_HORIZONTAL_M
    if not flat.all():  # no horizontal distance left: the body's height or the range is off
        counts["unused: range not longer than its anchor's height above the body"] += int(
            (~flat).sum()
        )
        arr, dz = arr[flat], dz[flat]
        if not len(arr):
            return None, z_m
    t = arr[:, 0]
    pose, times = states_of(t, config.body.step_s)
    anchor_of = arr[:, 2].astype(int)
    slant = arr[:, 3]
    h = np.sqrt(slant**2 - dz**2)
    # the horizontal range's sigma (its slant's times r / h, at most 10), to 0.1 %: ranges of
    # one declared sigma share a noise model
    sigma_h = arr[:, 4] * np.round(np.clip(slant / h, 1.0, 10.0), 3)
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


def body_claim(record: Record, tag_body: dict[str, str], bodies: Collection[str]) -> str | None:
    """What a record is to the bodies: the body whose tag's range it is, a reason (`unused:
    ...`) when it names a body or a tag otherwise (a body's own ID is not a node's), or None
    when it is none of theirs."""
    if isinstance(record, Range):
        if record.a in bodies or record.b in bodies:
            return "unused: range naming a body (its tags range, not the body)"
        return tag_body.get(record.a) or tag_body.get(record.b)
    if isinstance(record, Anchor | Truth | Estimate | Body):
        return None
    node = getattr(record, "id", None)
    if node in tag_body:
        return f"unused: {type(record).__name__.lower()} of a body's tag"
    if node in bodies:
        return f"unused: {type(record).__name__.lower()} of a body (it takes its tags' ranges)"
    return None


def smooth_bodies(
    records: Sequence[Record], config: EstimatorConfig, counts: Counter[str]
) -> tuple[list[Record], list[BodyResult]]:
    """Every body the records declare, smoothed from its tags' ranges to anchors; returns the
    records left for the other estimators and the bodies' results. A tag's other records are
    counted unused; `body` records are taken."""
    if not any(isinstance(r, Body) for r in records):
        return list(records), []
    anchors: dict[str, np.ndarray] = {}
    for r in records:
        if isinstance(r, Anchor):
            anchors.setdefault(r.id, np.asarray(r.xyz, float))
    bodies = bodies_of(records, counts, frozenset(anchors))
    tag_body = {tag: b.body_id for b in bodies.values() for tag in b.offsets}
    ranges: dict[str, list[Range]] = {b: [] for b in bodies}
    rest: list[Record] = []
    for r in records:
        if isinstance(r, Body):
            counts["used: body record"] += 1
        elif (claim := body_claim(r, tag_body, bodies)) is None:
            rest.append(r)
        elif claim.startswith("unused:"):
            counts[claim] += 1
        else:
            ranges[claim].append(r)  # type: ignore[arg-type]
    results = []
    for body_id in sorted(bodies):
        result = smooth_body(bodies[body_id], ranges[body_id], anchors, config)
        counts.update(result.counts)
        results.append(result)
    return rest, results
