"""A start for a peer network without any prior layout (Locate3D leaves the first estimate
to future work; fgloc may not).

With angles, a spanning tree fixes every node relative to its parent: from a root (an
anchor where there is one), a child is placed along the parent's measured bearing at the
measured range, and its yaw is taken from its own bearing back to any placed node — the
reciprocal-angle relation of the paper's eq. 8, (θ_ij + γ_i) - (θ_ji + γ_j) = π, solved
link by link. Nodes reached by ranges only are trilaterated from three or more placed
neighbours. The layout, built in the root's frame, is then turned about z and shifted onto
the anchors (least squares); roll and pitch start level and are left to the solver.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import gtsam
import numpy as np
from scipy.optimize import least_squares

from factors.peer import body_unit
from fgloc.measurements import Peer

Angles = dict[tuple[str, str], tuple[np.ndarray, float]]  # (a, b) -> (a's body unit, range)


def tree_start(
    nodes: Sequence[str], peers: Sequence[Peer], anchors: dict[str, np.ndarray]
) -> dict[str, gtsam.Pose3]:
    """A pose for every node (unreachable ones at the anchors' centroid, level)."""
    angles: Angles = {
        (p.a, p.b): (body_unit(p.azimuth, p.elevation), p.range)
        for p in peers
        if p.azimuth is not None and p.elevation is not None
    }
    ranges: dict[str, dict[str, float]] = defaultdict(dict)
    for p in peers:
        ranges[p.a][p.b] = ranges[p.b][p.a] = p.range
    if not nodes:
        return {}
    root = _root(nodes, angles, anchors)
    world_p: dict[str, np.ndarray] = {root: anchors.get(root, np.zeros(3))}
    yaw: dict[str, float] = {root: 0.0}
    progress = True
    while progress:
        progress = _grow_by_angles(world_p, yaw, angles) or _grow_by_ranges(world_p, ranges)
        for n in list(world_p):
            if n not in yaw:
                found = _yaw_from_reciprocal(n, world_p, angles)
                if found is not None:
                    yaw[n] = found
    centre = np.mean(list(anchors.values()), axis=0) if anchors else np.zeros(3)
    poses = {n: gtsam.Pose3(gtsam.Rot3.Yaw(yaw.get(n, 0.0)), world_p.get(n, centre)) for n in nodes}
    return _onto_anchors(poses, anchors, set(world_p))


def _root(nodes: Sequence[str], angles: Angles, anchors: dict[str, np.ndarray]) -> str:
    degree: dict[str, int] = defaultdict(int)
    for a, b in angles:
        degree[a] += 1
        degree[b] += 1
    pool = [n for n in nodes if n in anchors] or list(nodes)
    return max(pool, key=lambda n: (degree[n], n))


def _grow_by_angles(world_p: dict[str, np.ndarray], yaw: dict[str, float], angles: Angles) -> bool:
    """Place every node a placed, oriented node measured with angles; True if any."""
    grew = False
    for (a, b), (u, r) in angles.items():
        if a in world_p and a in yaw and b not in world_p:
            world_p[b] = world_p[a] + gtsam.Rot3.Yaw(yaw[a]).rotate(u * r)
            grew = True
    return grew


def _yaw_from_reciprocal(n: str, world_p: dict[str, np.ndarray], angles: Angles) -> float | None:
    """n's yaw from its own bearings to placed nodes (eq. 8, a circular mean over them)."""
    offsets = []
    for (a, b), (u, _) in angles.items():
        if a == n and b in world_p:
            seen = world_p[b] - world_p[n]
            if np.hypot(seen[0], seen[1]) > 1e-6 and np.hypot(u[0], u[1]) > 1e-6:
                offsets.append(np.arctan2(seen[1], seen[0]) - np.arctan2(u[1], u[0]))
    if not offsets:
        return None
    return float(np.arctan2(np.mean(np.sin(offsets)), np.mean(np.cos(offsets))))


def _grow_by_ranges(world_p: dict[str, np.ndarray], ranges: dict[str, dict[str, float]]) -> bool:
    """Trilaterate one node with three or more placed neighbours (the best-connected)."""
    candidates = [
        (sum(1 for m in ranges[n] if m in world_p), n) for n in ranges if n not in world_p
    ]
    candidates = [(k, n) for k, n in candidates if k >= 3]
    if not candidates:
        return False
    _, n = max(candidates)
    known = [(world_p[m], r) for m, r in ranges[n].items() if m in world_p]
    centres = np.array([c for c, _ in known])
    dist = np.array([r for _, r in known])
    fit = least_squares(
        lambda x: np.linalg.norm(centres - x, axis=1) - dist,
        centres.mean(axis=0) + np.array([0.5, 0.5, 0.0]),
        loss="huber",
    )
    world_p[n] = fit.x
    return True


def _onto_anchors(
    poses: dict[str, gtsam.Pose3], anchors: dict[str, np.ndarray], placed: set[str]
) -> dict[str, gtsam.Pose3]:
    """Turn about z and shift the layout onto the placed anchors (least squares)."""
    pairs = [(poses[a].translation(), xyz) for a, xyz in anchors.items() if a in placed]
    if len(pairs) < 2:
        return poses
    src = np.array([s for s, _ in pairs])
    dst = np.array([d for _, d in pairs])
    src_c, dst_c = src - src.mean(axis=0), dst - dst.mean(axis=0)
    cross = np.sum(src_c[:, 0] * dst_c[:, 1] - src_c[:, 1] * dst_c[:, 0])
    dot = np.sum(src_c[:, 0] * dst_c[:, 0] + src_c[:, 1] * dst_c[:, 1])
    turn = gtsam.Rot3.Yaw(float(np.arctan2(cross, dot)))
    shift = dst.mean(axis=0) - turn.rotate(src.mean(axis=0))
    return {
        n: gtsam.Pose3(turn.compose(p.rotation()), turn.rotate(p.translation()) + shift)
        for n, p in poses.items()
    }
