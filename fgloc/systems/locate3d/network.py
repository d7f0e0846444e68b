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

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.attitude import attitude_factor
from factors.peer import body_unit, peer_factor
from fgloc.core.config import EstimatorConfig
from fgloc.core.keys import pose_key
from fgloc.core.records import (
    Anchor,
    Attitude,
    CameraTrack,
    Estimate,
    Fix,
    Peer,
    Record,
    mat3,
    record_time,
    vec3,
)
from fgloc.systems.locate3d.frames import FrameHold
from fgloc.systems.locate3d.incremental import Factor, grow_and_solve, polish, values_of
from fgloc.systems.locate3d.initialize import decomposition_start, tilt_of
from fgloc.systems.locate3d.rigidity import WORLD, Determinacy, Link, determinacy

DEFAULT_SIGMA_RANGE_M = 0.1
DEFAULT_SIGMA_ANGLE_RAD = np.deg2rad(4.0)
DEFAULT_SIGMA_TILT_RAD = np.deg2rad(1.0)  # an IMU's roll and pitch
FOV_RAD = np.deg2rad(60.0)
COVARIANCE_NODES = 5000  # marginals of larger networks take longer than their solve
FOV_MARGIN_SIGMAS = 2.0  # a true bearing at the edge of the view, measured with its noise
ANGLE_GATE_SIGMAS = 5.0  # an angle this far from the start's bearing is not believed


@dataclass
class NetworkResult:
    estimates: list[Estimate]
    counts: Counter[str] = field(default_factory=Counter)
    poses: dict[str, gtsam.Pose3] = field(default_factory=dict)
    rigidity: Determinacy | None = None
    seconds: dict[str, float] = field(default_factory=dict)  # wall time per stage


def solve_network(
    records: list[Record],
    config: EstimatorConfig | None = None,
    fov_rad: float = FOV_RAD,
    previous: Mapping[str, gtsam.Pose3] | None = None,
    covariances: bool | None = None,
) -> NetworkResult:
    """Every node's position and orientation from the peer records (and anchors). With
    `previous` poses (the last solution, the nodes since moved a little), an update: the
    solve starts from them and stays in their basin (a node new since starts from no prior
    layout); without, it starts from no prior layout and is grown where the direct fit
    fails its chi-square test (`grow_and_solve`). Covariances (`covariances`, by default up to
    `COVARIANCE_NODES` nodes) come from the solved graph's marginals."""
    config = config or EstimatorConfig()
    counts: Counter[str] = Counter()
    clock = _Stages()
    surveyed = {r.id: np.asarray(r.xyz, dtype=float) for r in records if isinstance(r, Anchor)}
    attitudes = {r.id: r for r in records if isinstance(r, Attitude)}
    tilt = {n: tilt_of(a.roll, a.pitch) for n, a in attitudes.items()}
    peers = _unique_links([r for r in records if isinstance(r, Peer)], counts)
    peers = _reciprocal_agreement([_in_view(p, fov_rad, counts) for p in peers], tilt, counts)
    ranged = {n for p in peers for n in (p.a, p.b)}
    virtual = virtual_anchors(records, ranged - set(surveyed), counts)
    anchors = {**{n: xyz for n, (xyz, _) in virtual.items()}, **surveyed}  # rigidity's view
    nodes = sorted(ranged | set(surveyed))
    index = {n: i for i, n in enumerate(nodes)}
    key_of = {n: pose_key(index[n]) for n in nodes}
    state = determinacy(nodes, _links(peers), anchors.keys())
    if previous is not None and all(n in previous for n in nodes):
        start = {n: previous[n] for n in nodes}  # an update: the last solution is the start
    else:
        start = decomposition_start(state, peers, anchors, tilt)
        start = {n: (previous or {}).get(n, pose) for n, pose in start.items()}
    clock.lap("initialize")
    factors = _factors(peers, attitudes, index, config, counts)
    factors += _gauge(index, start, state)
    priors = _anchor_priors(index, surveyed, config) + _virtual_priors(index, virtual)
    if previous is not None:
        solved, iterations = polish(factors + priors, values_of(start, key_of))
    else:
        solved, iterations, grown = grow_and_solve(factors, priors, start, key_of, state, anchors)
        if grown:
            counts["solves grown in order (the direct fit failed its chi-square test)"] += 1
    poses = {n: solved.atPose3(key_of[n]) for n in nodes}
    agreeing = [_agreeing(p, poses, counts) for p in peers]
    if agreeing != peers:  # wrong angles set aside: solve again from here, without them
        peers = agreeing
        state = determinacy(nodes, _links(peers), anchors.keys())
        factors = _factors(peers, attitudes, index, config, Counter())
        factors += _gauge(index, poses, state)
        solved, more = polish(factors + priors, solved)
        iterations += more
        poses = {n: solved.atPose3(key_of[n]) for n in nodes}
    counts["solver iterations"] += iterations
    counts["peer factors"] += len(peers)
    clock.lap("solve")
    if covariances is None:
        covariances = len(nodes) <= COVARIANCE_NODES
        if not covariances:
            counts[f"covariances not computed (more than {COVARIANCE_NODES} nodes)"] += 1
    covs = _covariances(factors + priors, solved, nodes, key_of) if covariances else {}
    clock.lap("covariances")
    t = max((p.t for p in peers), default=0.0)
    estimates = [_estimate(t, n, poses[n], covs.get(n), state) for n in nodes if n not in surveyed]
    _count_groups(state, surveyed, estimates, counts)
    return NetworkResult(estimates, counts, poses, state, clock.seconds)


class _Stages:
    """Wall time per stage, s."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - self._last
        self._last = now


def _factors(
    peers: list[Peer],
    attitudes: dict[str, Attitude],
    index: dict[str, int],
    config: EstimatorConfig,
    counts: Counter[str],
) -> list[Factor]:
    """A native bearing-range (or range) factor per peer record, an attitude factor per IMU
    tilt; each with the nodes it ties."""
    kernel = (config.range.kernel, config.range.kernel_k)
    out: list[Factor] = []
    for p in peers:
        factor = peer_factor(
            pose_key(index[p.a]),
            pose_key(index[p.b]),
            p.range,
            p.azimuth,
            p.elevation,
            _range_sigma(p, config),
            p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD,
            kernel,
        )
        out.append((factor, (p.a, p.b)))
    for att in (a for a in attitudes.values() if a.id in index):
        sigma = att.sigma or DEFAULT_SIGMA_TILT_RAD
        out.append(
            (attitude_factor(pose_key(index[att.id]), att.roll, att.pitch, sigma), (att.id,))
        )
        counts["attitude factors"] += 1
    return out


def solve_epochs(
    records: list[Record],
    config: EstimatorConfig | None = None,
    epoch_s: float = 1.0,
    hold_frames: bool = True,
    counts: Counter[str] | None = None,
) -> list[NetworkResult]:
    """A network that moves: its timed records in epochs of `epoch_s` (peers, attitudes,
    fixes), each solved with the untimed ones (anchors) as an update from the epoch before;
    a network without anchors kept in the frame of its first epoch (`FrameHold`; not
    `hold_frames`: each epoch in the frame its gauge gives, as before issue 27). Camera
    tracks (`camera_track`) are registered to the nodes' solved trajectories
    (`virtual.register_tracks`: the one error it must not make is a wrong node) and the
    registered ones become `fix` records, virtual anchors: then every epoch is solved
    again with them. What the registration did goes into `counts`."""
    tracks = [r for r in records if isinstance(r, CameraTrack)]
    rest: list[Record] = [r for r in records if not isinstance(r, CameraTrack)]
    out = _solve_epochs(rest if tracks else records, config, epoch_s, hold_frames)
    if not tracks:
        return out
    from fgloc.systems.locate3d.virtual import (
        node_trajectories,
        register_tracks,
        virtual_anchor_fixes,
    )

    trajectories = node_trajectories(e for r in out for e in r.estimates)
    registered = register_tracks(tracks, trajectories)
    fixes = virtual_anchor_fixes(tracks, registered)
    tally = counts if counts is not None else Counter()
    tally["camera_track records"] += len(tracks)
    tally["camera tracks registered to nodes (virtual anchors)"] += len(registered)
    if not fixes:
        return out
    return _solve_epochs([*rest, *fixes], config, epoch_s, hold_frames)


def _solve_epochs(
    records: list[Record], config: EstimatorConfig | None, epoch_s: float, hold_frames: bool
) -> list[NetworkResult]:
    static = [r for r in records if record_time(r) is None]
    epochs: dict[int, list[Record]] = {}
    for r in records:
        t = record_time(r)
        if t is not None:
            epochs.setdefault(int(np.floor(t / epoch_s)), []).append(r)
    out: list[NetworkResult] = []
    previous: dict[str, gtsam.Pose3] | None = None
    hold = FrameHold()
    for k in sorted(epochs):
        if not any(isinstance(r, Peer) for r in epochs[k]):
            continue
        result = solve_network(static + epochs[k], config, previous=previous)
        if hold_frames:
            levelled = {r.id for r in static + epochs[k] if isinstance(r, Attitude)}
            result.estimates, result.poses = hold.hold(
                result.estimates, result.poses, levelled, result.counts
            )
        out.append(result)
        previous = result.poses
    return out


def _range_sigma(p: Peer, config: EstimatorConfig) -> float:
    """fgloc's range model, as for every other range: the record's sigma (or the default),
    with the NLOS and multipath term in quadrature, never below the floor."""
    sigma = float(np.hypot(p.sigma_range or config.range.sigma_m, config.range.extra_sigma_m))
    return max(sigma, config.range.sigma_floor_m)


def _estimate(
    t: float, n: str, pose: gtsam.Pose3, cov: np.ndarray | None, state: Determinacy
) -> Estimate:
    """One node's estimate; heading only where the node's own bearings fixed it, and where
    the node stands: determined or not, its rigid group, and its frame."""
    group = state.group_of[n]
    oriented = n in next(g.oriented for g in state.groups if g.id == group)
    frame = "world" if state.has_world(n) else f"local:{state.component_of[n]}"
    return Estimate(
        t,
        n,
        vec3(pose.translation()),
        mat3(cov) if cov is not None else None,
        rpy=vec3(pose.rotation().rpy()) if oriented else None,
        extra=({} if oriented else {"orientation": "undetermined"})
        | {"determined": n in state.placed, "group": group, "frame": frame},
    )


def _count_groups(
    state: Determinacy,
    anchors: dict[str, np.ndarray],
    estimates: list[Estimate],
    counts: Counter[str],
) -> None:
    counts["nodes not uniquely determined (rigidity)"] += sum(
        1 for e in estimates if not e.extra["determined"]
    )
    counts["nodes with orientation undetermined"] += sum(1 for e in estimates if e.rpy is None)
    counts["rigid groups floating (not tied to the reference)"] += len(state.open_groups)
    local = {e.extra["frame"] for e in estimates if e.extra["frame"] != "world"}
    if local:
        counts["components solved in a local frame of their own"] += len(local)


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
    out: list[Peer] = []
    for p in peers:
        if (p.a, p.b) in seen:
            counts["unused: peer link listed twice (first kept)"] += 1
            continue
        seen.add((p.a, p.b))
        out.append(p)
    return out


def range_only(p: Peer) -> Peer:
    """The record without its angles."""
    return Peer(p.t, p.a, p.b, p.range, None, None, p.sigma_range, p.sigma_angle, p.rx_dbm)


def _in_view(p: Peer, fov_rad: float, counts: Counter[str]) -> Peer:
    """Angles outside the field of view (off the body's x axis, by more than their noise
    could carry a bearing at its edge) count as range only."""
    if p.azimuth is None or p.elevation is None:
        counts["peer: range only"] += 1
        return range_only(p)
    off_axis = float(np.arccos(np.clip(body_unit(p.azimuth, p.elevation)[0], -1.0, 1.0)))
    if off_axis > fov_rad + FOV_MARGIN_SIGMAS * (p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD):
        counts["peer: angles outside the field of view, used as range only"] += 1
        return range_only(p)
    return p


RECIPROCAL_GATE_SIGMAS = 5.0


def _reciprocal_agreement(
    peers: list[Peer], tilt: dict[str, gtsam.Rot3], counts: Counter[str]
) -> list[Peer]:
    """a's bearing to b and b's to a, levelled by each one's tilt, must point in opposite
    directions in height: their elevations sum to zero whatever the yaws. Where they are
    further apart than the angles' noise allows, one of the two is wrong and nothing says
    which: both are used as range only, and counted."""
    by_pair = {(p.a, p.b): p for p in peers if p.azimuth is not None and p.elevation is not None}
    wrong: set[tuple[str, str]] = set()
    for (a, b), p in by_pair.items():
        q = by_pair.get((b, a))
        if q is None or (b, a) in wrong:
            continue
        up_ab = _level_elevation(p, tilt.get(a))
        up_ba = _level_elevation(q, tilt.get(b))
        sigma = np.hypot(
            p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD, q.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD
        )
        sigma = float(np.hypot(sigma, 2 * DEFAULT_SIGMA_TILT_RAD))
        if abs(up_ab + up_ba) > RECIPROCAL_GATE_SIGMAS * sigma:
            wrong |= {(a, b), (b, a)}
    if wrong:
        counts["peer: reciprocal angles contradict each other, both used as range only"] += (
            len(wrong) // 2
        )
    return [range_only(p) if (p.a, p.b) in wrong else p for p in peers]


def _level_elevation(p: Peer, tilt: gtsam.Rot3 | None) -> float:
    assert p.azimuth is not None and p.elevation is not None
    u = body_unit(p.azimuth, p.elevation)
    if tilt is not None:
        u = tilt.rotate(u)
    return float(np.arcsin(np.clip(u[2], -1.0, 1.0)))


def _agreeing(p: Peer, solved: dict[str, gtsam.Pose3], counts: Counter[str]) -> Peer:
    """Angles far from the bearing the solution predicts (a reflection, a wrong peak)
    count as range only: the solution is the one every other link agrees on, so an angle
    it misses by `ANGLE_GATE_SIGMAS` is not believed."""
    if p.azimuth is None or p.elevation is None:
        return p
    sigma = p.sigma_angle or DEFAULT_SIGMA_ANGLE_RAD
    a, b = solved[p.a], solved[p.b]
    predicted = a.rotation().unrotate(b.translation() - a.translation())
    predicted = predicted / max(float(np.linalg.norm(predicted)), 1e-9)
    measured = body_unit(p.azimuth, p.elevation)
    angle = float(np.arccos(np.clip(predicted @ measured, -1.0, 1.0)))
    if angle > max(ANGLE_GATE_SIGMAS * sigma, np.deg2rad(30.0)):
        counts["peer: angles inconsistent with the orientation, used as range only"] += 1
        return range_only(p)
    return p


WEAK_SIGMAS = np.array([np.pi, np.pi, np.pi, 100.0, 100.0, 100.0])  # rad, m: "not known"


def _anchor_priors(
    index: dict[str, int], anchors: dict[str, np.ndarray], config: EstimatorConfig
) -> list[Factor]:
    """Anchors' positions as priors on their poses' translations."""
    exact = gtsam.noiseModel.Isotropic.Sigma(3, config.anchor.exact_sigma_m)
    return [
        (
            gtsam.PoseTranslationPrior3D(pose_key(index[a]), gtsam.Pose3(gtsam.Rot3(), xyz), exact),
            (a,),
        )
        for a, xyz in anchors.items()
    ]


def virtual_anchors(
    records: Sequence[Record], nodes: set[str], counts: Counter[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each node's `fix` records (a camera's registered track, a GPS: Locate3D's virtual
    anchors) as one position and σ per axis: the σ-weighted mean of its fixes, its σ the
    fixes' typical σ (not shrunk by their number: a camera's errors along one track are
    not independent). Fixes of nodes no peer record ranges, and `camera_track` records (to
    be registered first: `fgloc.systems.locate3d.virtual`), are counted and not used."""
    by_node: dict[str, list[Fix]] = {}
    for r in records:
        if isinstance(r, Fix):
            if r.id in nodes:
                by_node.setdefault(r.id, []).append(r)
            else:
                counts["unused: fix of a node no peer record ranges (or of an anchor)"] += 1
        elif isinstance(r, CameraTrack):
            counts["unused: camera_track (registered only over epochs: solve_epochs)"] += 1
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for n, fixes in sorted(by_node.items()):
        xyz = np.array([f.xyz for f in fixes], dtype=float)
        sigma = np.array([np.broadcast_to(np.asarray(f.sigma, float), 3) for f in fixes])
        w = 1.0 / np.maximum(sigma, 1e-6) ** 2
        out[n] = (np.sum(w * xyz, axis=0) / np.sum(w, axis=0), np.sqrt(np.mean(sigma**2, axis=0)))
    if out:
        counts["nodes held by fix records (virtual anchors)"] += len(out)
        counts["fix records used"] += sum(len(f) for f in by_node.values())
    return out


def _virtual_priors(
    index: dict[str, int], virtual: Mapping[str, tuple[np.ndarray, np.ndarray]]
) -> list[Factor]:
    """Virtual anchors' positions as priors on their poses' translations, with their σ."""
    return [
        (
            gtsam.PoseTranslationPrior3D(
                pose_key(index[n]),
                gtsam.Pose3(gtsam.Rot3(), xyz),
                gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sigma, 1e-3)),
            ),
            (n,),
        )
        for n, (xyz, sigma) in virtual.items()
    ]


def _gauge(
    index: dict[str, int], start: dict[str, gtsam.Pose3], state: Determinacy
) -> list[Factor]:
    """A component without anchors gets its reference group's first node fixed (a local
    frame). What the links leave free — a floating group's place, the heading of a node
    that saw nothing — gets a prior that says it is not known, so the solve and its
    covariances stay well posed."""
    out: list[Factor] = []
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
    weak = gtsam.noiseModel.Diagonal.Sigmas(WEAK_SIGMAS)
    for group in state.groups:
        first = sorted(group.members)[0]
        if group.reference and group.id != WORLD:
            out.append(
                (gtsam.PriorFactorPose3(pose_key(index[first]), start[first], tight), (first,))
            )
        elif not group.reference:
            out.append(
                (gtsam.PriorFactorPose3(pose_key(index[first]), start[first], weak), (first,))
            )
        for n in sorted(group.members - group.oriented):
            if state.group_of[n] == group.id:
                out.append((gtsam.PriorFactorPose3(pose_key(index[n]), start[n], weak), (n,)))
    return out


def _covariances(
    factors: list[Factor], solved: gtsam.Values, nodes: list[str], key_of: dict[str, int]
) -> dict[str, np.ndarray]:
    """Position covariance (world axes) of every node; none where the graph leaves a node
    undetermined."""
    graph = gtsam.NonlinearFactorGraph()
    for factor, _ in factors:
        graph.add(factor)
    try:
        marginals = gtsam.Marginals(graph, solved)
    except RuntimeError:
        return {}
    out = {}
    for n in nodes:
        cov6 = marginals.marginalCovariance(key_of[n])  # tangent: rotation, translation
        R = solved.atPose3(key_of[n]).rotation().matrix()
        out[n] = R @ cov6[3:, 3:] @ R.T  # Pose3's translation tangent is in the body frame
    return out
