"""A static network of peers (Locate3D): every node a Pose3, every `peer` record a native
bearing-range factor (range only where the angles are missing), anchors' positions as priors
on their poses' translations, solved by Levenberg-Marquardt from a start built without any
prior layout (`initialize.py`).

Angles outside the antenna's field of view (`fov_rad` off the body's x axis) are taken as
range only and counted, and so are angles that disagree with the start by more than a
chi-square bound. A link measured twice in the same direction is counted and its first
record kept. `attitude` records (an IMU's roll and pitch) constrain the tilt: with bearings
only inside a ±60° cone, the rotation about the boresight is otherwise poorly determined. A
node that measured no angle of its own has no heading to estimate: its estimate has no
`rpy` and says `"orientation": "undetermined"`. Every estimate says whether the links
determine its node uniquely (`"determined"`, by the rules of `rigidity.py`). Without
anchors the result is in the frame of the start's root.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.attitude import attitude_factor
from factors.peer import body_unit, peer_factor
from fgloc.config import EstimatorConfig
from fgloc.keys import pose_key
from fgloc.locate3d.initialize import tree_start
from fgloc.locate3d.rigidity import Link, determinacy
from fgloc.measurements import Anchor, Attitude, Estimate, Peer, Record, mat3, vec3

DEFAULT_SIGMA_RANGE_M = 0.1
DEFAULT_SIGMA_ANGLE_RAD = np.deg2rad(4.0)
DEFAULT_SIGMA_TILT_RAD = np.deg2rad(1.0)  # an IMU's roll and pitch
FOV_RAD = np.deg2rad(60.0)
ANGLE_GATE_SIGMAS = 5.0  # an angle this far from the start's bearing is not believed


@dataclass
class NetworkResult:
    estimates: list[Estimate]
    counts: Counter[str] = field(default_factory=Counter)
    poses: dict[str, gtsam.Pose3] = field(default_factory=dict)


def solve_network(
    records: list[Record], config: EstimatorConfig | None = None, fov_rad: float = FOV_RAD
) -> NetworkResult:
    """Every node's position and orientation from the peer records (and anchors)."""
    config = config or EstimatorConfig()
    counts: Counter[str] = Counter()
    anchors = {r.id: np.asarray(r.xyz, dtype=float) for r in records if isinstance(r, Anchor)}
    peers = _unique_links([r for r in records if isinstance(r, Peer)], counts)
    peers = [_in_view(p, fov_rad, counts) for p in peers]
    nodes = sorted({n for p in peers for n in (p.a, p.b)} | set(anchors))
    index = {n: i for i, n in enumerate(nodes)}
    start = tree_start(nodes, peers, anchors)
    peers = [_agreeing(p, start, counts) for p in peers]
    graph = gtsam.NonlinearFactorGraph()
    kernel = (config.range.kernel, config.range.kernel_k)
    for p in peers:
        graph.add(
            peer_factor(
                pose_key(index[p.a]),
                pose_key(index[p.b]),
                p.range,
                p.azimuth,
                p.elevation,
                p.sigma_range or DEFAULT_SIGMA_RANGE_M,
                p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD,
                kernel,
            )
        )
    for att in (r for r in records if isinstance(r, Attitude) and r.id in index):
        sigma = att.sigma or DEFAULT_SIGMA_TILT_RAD
        graph.add(attitude_factor(pose_key(index[att.id]), att.roll, att.pitch, sigma))
        counts["attitude factors"] += 1
    _gauge(graph, nodes, index, anchors, start, config)
    values = gtsam.Values()
    for n in nodes:
        values.insert(pose_key(index[n]), start[n])
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    solved = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    counts["peer factors"] += len(peers)
    poses = {n: solved.atPose3(pose_key(index[n])) for n in nodes}
    covs = _covariances(graph, solved, nodes, index)
    t = max((p.t for p in peers), default=0.0)
    oriented = {p.a for p in peers if p.azimuth is not None}
    fixed = determinacy(nodes, _links(peers), anchors.keys())
    estimates = [
        Estimate(
            t,
            n,
            vec3(poses[n].translation()),
            mat3(covs[n]) if n in covs else None,
            rpy=vec3(poses[n].rotation().rpy()) if n in oriented else None,
            extra=({} if n in oriented else {"orientation": "undetermined"})
            | {"determined": n in fixed.placed},
        )
        for n in nodes
        if n not in anchors
    ]
    counts["nodes not uniquely determined (rigidity)"] += sum(
        1 for e in estimates if not e.extra["determined"]
    )
    counts["nodes with orientation undetermined"] += sum(1 for e in estimates if e.rpy is None)
    return NetworkResult(estimates, counts, poses)


def _links(peers: list[Peer]) -> list[Link]:
    """The measured links as the rigidity rules take them: ranged both ways or one, with
    who saw whom."""
    seen: dict[tuple[str, str], list[bool]] = {}
    for p in peers:
        u, v = sorted((p.a, p.b))
        sees = seen.setdefault((u, v), [False, False])
        if p.azimuth is not None:
            sees[0 if p.a == u else 1] = True
    return [Link(u, v, ab, ba) for (u, v), (ab, ba) in seen.items()]


def _unique_links(peers: list[Peer], counts: Counter[str]) -> list[Peer]:
    seen: set[tuple[str, str]] = set()
    out = []
    for p in peers:
        if (p.a, p.b) in seen:
            counts["unused: peer link listed twice (first kept)"] += 1
            continue
        seen.add((p.a, p.b))
        out.append(p)
    return out


def _range_only(p: Peer) -> Peer:
    return Peer(p.t, p.a, p.b, p.range, None, None, p.sigma_range, p.sigma_angle, p.rx_dbm)


def _in_view(p: Peer, fov_rad: float, counts: Counter[str]) -> Peer:
    """Angles outside the field of view (off the body's x axis) count as range only."""
    if p.azimuth is None or p.elevation is None:
        counts["peer: range only"] += 1
        return _range_only(p)
    off_axis = float(np.arccos(np.clip(body_unit(p.azimuth, p.elevation)[0], -1.0, 1.0)))
    if off_axis > fov_rad:
        counts["peer: angles outside the field of view, used as range only"] += 1
        return _range_only(p)
    return p


def _agreeing(p: Peer, start: dict[str, gtsam.Pose3], counts: Counter[str]) -> Peer:
    """Angles far from the bearing the start predicts (a reflection, a wrong peak) count
    as range only; the start's own angles came from a spanning tree of these records, so
    only grossly wrong ones are caught here."""
    if p.azimuth is None or p.elevation is None:
        return p
    sigma = p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD
    a, b = start[p.a], start[p.b]
    predicted = a.rotation().unrotate(b.translation() - a.translation())
    predicted = predicted / max(float(np.linalg.norm(predicted)), 1e-9)
    measured = body_unit(p.azimuth, p.elevation)
    angle = float(np.arccos(np.clip(predicted @ measured, -1.0, 1.0)))
    if angle > max(ANGLE_GATE_SIGMAS * sigma, np.deg2rad(30.0)):
        counts["peer: angles inconsistent with the orientation, used as range only"] += 1
        return _range_only(p)
    return p


def _gauge(
    graph: gtsam.NonlinearFactorGraph,
    nodes: list[str],
    index: dict[str, int],
    anchors: dict[str, np.ndarray],
    start: dict[str, gtsam.Pose3],
    config: EstimatorConfig,
) -> None:
    """Anchors' positions as priors on their translations; without anchors, the start's
    root pose fixed (a local frame)."""
    sigma = config.anchor.exact_sigma_m
    for a, xyz in anchors.items():
        noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        graph.add(
            gtsam.PoseTranslationPrior3D(pose_key(index[a]), gtsam.Pose3(gtsam.Rot3(), xyz), noise)
        )
    if not anchors and nodes:
        root = nodes[0]
        noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
        graph.add(gtsam.PriorFactorPose3(pose_key(index[root]), start[root], noise))


def _covariances(
    graph: gtsam.NonlinearFactorGraph, solved: gtsam.Values, nodes: list[str], index: dict[str, int]
) -> dict[str, np.ndarray]:
    """Position covariance (world axes) of every node; none where the graph leaves a node
    undetermined."""
    try:
        marginals = gtsam.Marginals(graph, solved)
    except RuntimeError:
        return {}
    out = {}
    for n in nodes:
        cov6 = marginals.marginalCovariance(pose_key(index[n]))  # tangent: rotation, translation
        R = solved.atPose3(pose_key(index[n])).rotation().matrix()
        out[n] = R @ cov6[3:, 3:] @ R.T  # Pose3's translation tangent is in the body frame
    return out
