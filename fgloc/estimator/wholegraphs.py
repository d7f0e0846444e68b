"""Nodes the smoother solves whole, apart from the round-by-round chains: rigid bodies with
several tags (`bodies.py`), nodes that range anchors only (`anchored.py`) and nodes that log
odometry (`posegraph.py`)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Estimate, Odometry, Range, Record, Truth
from fgloc.core.results import NodeStatus
from fgloc.estimator.anchored import smooth_anchored
from fgloc.estimator.bodies import BodyResult, smooth_bodies
from fgloc.estimator.posegraph import PoseGraphResult, smooth_odometry_node

StatusFn = Callable[[NodeStatus, Sequence[Estimate]], None]


def whole_graphs(
    records: Sequence[Record],
    config: EstimatorConfig,
    counts: Counter[str],
    warn: Callable[[str], None],
    status: StatusFn,
) -> tuple[list[Record], list[PoseGraphResult | BodyResult]]:
    """Smooth every rigid body, every node that ranges anchors only and every node with
    odometry (that is not an anchor) against the anchors; returns the other records and the
    results. `status` hears of each node when its solve starts (pending, no estimates: an
    interrupted run says so) and when it ends. What a pose graph does not use of its node
    is counted."""
    records, bodies = smooth_bodies(records, config, counts)
    records, points = smooth_anchored(records, config, counts)
    bodies += points
    for body in bodies:
        status(body.status, body.estimates)
    odometry_nodes = {r.id for r in records if isinstance(r, Odometry)}
    if not odometry_nodes:
        return list(records), list(bodies)
    anchors: dict[str, np.ndarray] = {}
    for r in records:
        if isinstance(r, Anchor):
            anchors.setdefault(r.id, np.asarray(r.xyz, float))
    posed = odometry_nodes - set(anchors)
    results: list[PoseGraphResult | BodyResult] = list(bodies)
    for node_id in sorted(posed):
        odometry = [r for r in records if isinstance(r, Odometry) and r.id == node_id]
        ranges = [r for r in records if isinstance(r, Range) and node_id in (r.a, r.b)]
        status(NodeStatus(node_id, "pending", "being smoothed (pose graph)"), [])
        result = smooth_odometry_node(node_id, odometry, ranges, anchors, config)
        results.append(result)
        status(result.status, result.estimates)
        counts.update(result.counts)
        warn(result.calibration_note())
    rest: list[Record] = []
    for r in records:
        if not _involves(r, posed):
            rest.append(r)
        elif not isinstance(r, Odometry | Range | Truth | Estimate):
            kind = type(r).__name__.lower()
            counts[f"unused: {kind} of an odometry node (pose graph)"] += 1
    return rest, results


def _involves(record: Record, nodes: set[str]) -> bool:
    """The record is a measurement of (or to) one of `nodes`."""
    if isinstance(record, Range):
        return record.a in nodes or record.b in nodes
    node_id = getattr(record, "id", None)
    return node_id in nodes and not isinstance(record, Anchor)
