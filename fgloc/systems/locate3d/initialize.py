"""A start for a peer network without any prior layout (Locate3D leaves the first estimate
to future work; fgloc may not).

The rigidity decomposition (`rigidity.py`) already says, rule by rule, how each node is
fixed relative to the nodes before it; this module replays those steps with the measured
numbers, each group in its own frame:

- "seen": a child along its oriented parent's measured bearing, at the measured range;
- "orient": a placed node's yaw from its own bearings to placed nodes (the reciprocal-angle
  relation of eq. 8, (θ_ij + γ_i) - (θ_ji + γ_j) = π, in least squares over them);
- "resection": position and yaw together from two or more own bearings (a 2-D Procrustes);
- "trilateration": ranges to four or more placed nodes (linear, then refined);
- "merge": the absorbed group's frame turned about z and shifted onto the shared nodes.

Bearings are levelled with each node's IMU tilt (`attitude` records) first, so every frame
differs from the world by a yaw and a shift only. Groups that float (not tied to the
anchors, or to their component's reference) are put next to what they are linked to: they
are undetermined, and their estimates say so.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence

import gtsam
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from factors.peer import body_unit
from fgloc.core.records import Peer
from fgloc.eval.align import fit_rigid
from fgloc.systems.locate3d.relax import relax_group
from fgloc.systems.locate3d.rigidity import WORLD, Determinacy, Step

Frame = dict[str, np.ndarray]  # node -> position in the group's frame


def decomposition_start(
    state: Determinacy,
    peers: Sequence[Peer],
    anchors: Mapping[str, np.ndarray],
    tilt: Mapping[str, gtsam.Rot3] | None = None,
) -> dict[str, gtsam.Pose3]:
    """A pose for every node of `state` (world frame where the anchors reach)."""
    replay = _Replay(peers, anchors, tilt or {})
    for step in state.steps:
        replay.apply(step)
    level_from: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
    range_from: dict[str, list[tuple[str, float]]] = defaultdict(list)
    for (a, b), v in replay.level.items():
        level_from[a].append((b, v))
    for (a, b), r in replay.range.items():
        range_from[a].append((b, r))
    for group in state.groups:
        frame, yaws = replay.frames[group.id], replay.yaws[group.id]
        fixed = {a: anchors[a] for a in group.members if a in anchors} if group.id == WORLD else {}
        level = {(a, b): v for a in yaws for b, v in level_from[a] if b in frame}
        ranges = {(a, b): r for a in frame for b, r in range_from[a] if b in frame}
        relax_group(frame, yaws, level, ranges, fixed)
    world_p, yaw = replay.assemble(state, anchors)
    _scaled_start(world_p, state, replay.range)
    upright = gtsam.Rot3()
    return {
        n: gtsam.Pose3(
            gtsam.Rot3.Yaw(yaw.get(n, 0.0)).compose((tilt or {}).get(n, upright)), world_p[n]
        )
        for n in state.group_of
    }


def tilt_of(roll_rad: float, pitch_rad: float) -> gtsam.Rot3:
    return gtsam.Rot3.Ypr(0.0, pitch_rad, roll_rad)


def yaw_fit(level: np.ndarray, world: np.ndarray) -> float:
    """The turn about z that best takes the rows of `level` onto those of `world`."""
    cross = np.sum(level[:, 0] * world[:, 1] - level[:, 1] * world[:, 0])
    dot = np.sum(level[:, 0] * world[:, 0] + level[:, 1] * world[:, 1])
    return float(np.arctan2(cross, dot))


def _turn(yaw_rad: float, v: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    v = np.asarray(v, dtype=float)
    return np.array([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]]).T


class _Replay:
    def __init__(
        self,
        peers: Sequence[Peer],
        anchors: Mapping[str, np.ndarray],
        tilt: Mapping[str, gtsam.Rot3],
    ) -> None:
        self.anchors = anchors
        self.level: dict[tuple[str, str], np.ndarray] = {}  # a's bearing to b, levelled, x range
        sums: dict[tuple[str, str], list[float]] = defaultdict(list)
        for p in peers:
            sums[tuple(sorted((p.a, p.b)))].append(p.range)  # type: ignore[index]
            if p.azimuth is not None and p.elevation is not None:
                turn = tilt.get(p.a, gtsam.Rot3())
                self.level[(p.a, p.b)] = turn.rotate(body_unit(p.azimuth, p.elevation) * p.range)
        self.range = {pair: float(np.mean(r)) for pair, r in sums.items()}
        self.frames: dict[int, Frame] = defaultdict(dict)
        self.yaws: dict[int, dict[str, float]] = defaultdict(dict)

    def apply(self, step: Step) -> None:
        g, n = step.group, step.node
        if step.kind == "anchor":
            self.frames[g][n] = np.asarray(self.anchors[n], dtype=float)
        elif step.kind == "seed":
            self.frames[g][n] = np.zeros(3)
            self.yaws[g][n] = 0.0
        elif step.kind == "place":
            self._place(g, n, step.rule, step.refs)
        elif step.kind == "orient":
            self._orient(g, n, step.refs)
        elif step.kind == "merge":
            self._merge(g, step.absorbed, step.refs)

    def _place(self, g: int, n: str, rule: str, refs: tuple[str, ...]) -> None:
        frame, yaws = self.frames[g], self.yaws[g]
        if rule == "seen":
            m = refs[0]
            frame[n] = frame[m] + _turn(yaws[m], self.level[(m, n)])
        elif rule == "resection":
            level = np.array([self.level[(n, m)] for m in refs])
            where = np.array([frame[m] for m in refs])
            yaw = yaw_fit(level - level.mean(axis=0), where - where.mean(axis=0))
            frame[n] = np.mean(where - _turn(yaw, level), axis=0)
            yaws[n] = yaw
        else:
            frame[n] = _trilaterate(
                np.array([frame[m] for m in refs]),
                np.array([self.range[tuple(sorted((n, m)))] for m in refs]),  # type: ignore[index]
            )

    def _orient(self, g: int, n: str, refs: tuple[str, ...]) -> None:
        frame = self.frames[g]
        level = np.array([self.level[(n, m)] for m in refs])
        self.yaws[g][n] = yaw_fit(level, np.array([frame[m] - frame[n] for m in refs]))

    def _merge(self, keep: int, gone: int, shared: tuple[str, ...]) -> None:
        to, frm = self.frames[keep], self.frames.pop(gone)
        yaw_to, yaw_frm = self.yaws[keep], self.yaws.pop(gone)
        common = sorted(frm.keys() & to.keys()) if len(shared) > 1 else list(shared)
        if len(common) == 1:
            turn = yaw_to[common[0]] - yaw_frm[common[0]]
        else:
            a = np.array([frm[s] for s in common])
            b = np.array([to[s] for s in common])
            turn = yaw_fit(a - a.mean(axis=0), b - b.mean(axis=0))
        shift = np.mean([to[s] - _turn(turn, frm[s]) for s in common], axis=0)
        for m, p in frm.items():
            if m not in to:
                to[m] = _turn(turn, p) + shift
        for m, y in yaw_frm.items():
            yaw_to.setdefault(m, y + turn)

    def assemble(
        self, state: Determinacy, anchors: Mapping[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Every node in its reference frame; floating groups shifted next to what they
        are linked to (in rounds, so a chain of them follows), the rest at the anchors'
        centroid."""
        world_p: dict[str, np.ndarray] = {}
        yaw: dict[str, float] = {}
        pending = []
        for group in state.groups:
            if group.reference:
                world_p.update(self.frames[group.id])
                yaw.update(self.yaws[group.id])
            else:
                pending.append(group)
        neighbours: dict[str, list[str]] = defaultdict(list)
        for a, b in self.range:
            neighbours[a].append(b)
            neighbours[b].append(a)
        while pending:
            left = []
            for group in pending:
                frame = self.frames[group.id]
                ties = [(m, m) for m in group.members if m in world_p]
                ties = ties or [
                    (m, o) for m in group.members for o in neighbours[m] if o in world_p
                ]
                if not ties:
                    left.append(group)
                    continue
                shift = np.mean([world_p[o] - frame[m] for m, o in ties], axis=0)
                for m in group.members:
                    if m not in world_p:
                        world_p[m] = frame[m] + shift
                        if m in self.yaws[group.id]:
                            yaw[m] = self.yaws[group.id][m]
            if len(left) == len(pending):
                break
            pending = left
        centre = np.mean(list(anchors.values()), axis=0) if anchors else np.zeros(3)
        for n in state.group_of:
            world_p.setdefault(n, centre)
        return world_p, yaw


LANDMARKS = 64  # of a landmark MDS: enough for 3-D, few enough for a city


def _scaled_start(
    world_p: dict[str, np.ndarray],
    state: Determinacy,
    ranges: Mapping[tuple[str, str], float],
) -> None:
    """Nodes no rule placed with anything (alone in their group: reached by ranges only,
    too few to trilaterate) start where a landmark multidimensional scaling of the
    shortest-path distances over the ranges puts them, turned and shifted (a reflection
    allowed: distances cannot tell a mirror image) onto the nodes the rules did place."""
    alone = {n for g in state.groups if not g.reference and len(g.members) == 1 for n in g.members}
    if not alone:
        return
    names = sorted({n for pair in ranges for n in pair})
    index = {n: i for i, n in enumerate(names)}
    rows = [index[a] for a, _ in ranges] + [index[b] for _, b in ranges]
    cols = [index[b] for _, b in ranges] + [index[a] for a, _ in ranges]
    dist = list(ranges.values()) * 2
    graph = coo_matrix((dist, (rows, cols)), shape=(len(names), len(names))).tocsr()
    _, label = connected_components(graph, directed=False)
    for comp in set(label[[index[n] for n in alone if n in index]]):
        members = [names[i] for i in np.flatnonzero(label == comp)]
        if len(members) >= 5:
            _scale_component(world_p, members, graph, index, alone)


def _scale_component(
    world_p: dict[str, np.ndarray],
    members: list[str],
    graph: csr_matrix,
    index: dict[str, int],
    alone: set[str],
) -> None:
    rng = np.random.default_rng(0)
    ids = np.array([index[n] for n in members])
    marks = rng.choice(ids, size=min(LANDMARKS, len(ids)), replace=False)
    far = dijkstra(graph, indices=marks)[:, ids]  # landmarks x members
    far[~np.isfinite(far)] = np.nanmax(far[np.isfinite(far)])
    xyz = _landmark_mds(far, [int(np.flatnonzero(ids == m)[0]) for m in marks])
    known = [k for k, n in enumerate(members) if n not in alone]
    if len(known) >= 4:
        src = xyz[known]
        dst = np.array([world_p[members[k]] for k in known])
        turn, shift = fit_rigid(src, dst, proper=False)
        xyz = xyz @ turn.T + shift
    for k, n in enumerate(members):
        if n in alone:
            world_p[n] = xyz[k]


def _landmark_mds(far: np.ndarray, marks: list[int]) -> np.ndarray:
    """de Silva and Tenenbaum's landmark MDS in 3-D: classical MDS of the landmarks, every
    point triangulated from its distances to them."""
    sq = far**2
    lm = sq[:, marks]
    centre = np.eye(len(marks)) - 1.0 / len(marks)
    values, vectors = np.linalg.eigh(-0.5 * centre @ lm @ centre)
    top = np.argsort(values)[::-1][:3]
    scale = np.sqrt(np.maximum(values[top], 1e-12))
    pseudo = vectors[:, top] / scale  # (landmarks, 3)
    return -0.5 * (sq - lm.mean(axis=1, keepdims=True)).T @ pseudo


def _trilaterate(centres: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """The point at `ranges` from `centres` (four or more): the linear solution of the
    differences of squared ranges, refined with a Huber loss."""
    a = 2.0 * (centres[1:] - centres[0])
    b = (
        ranges[0] ** 2
        - ranges[1:] ** 2
        + np.sum(centres[1:] ** 2, axis=1)
        - np.sum(centres[0] ** 2)
    )
    guess = np.linalg.lstsq(a, b, rcond=None)[0]
    if not np.all(np.isfinite(guess)):
        guess = centres.mean(axis=0)
    fit = least_squares(
        lambda x: np.linalg.norm(centres - x, axis=1) - ranges, guess, loss="huber", f_scale=0.3
    )
    return np.asarray(fit.x)
