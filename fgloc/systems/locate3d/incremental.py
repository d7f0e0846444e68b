"""The network solved the way the rigidity rules grew it: nodes enter an iSAM2 graph in the
order the rules placed them, a batch at a time, each with the factors that reach back to
nodes already in.

The replayed start (`initialize.py`) is locally right and globally drifted: headings carried
along a chain of bearings pick up a few degrees a hop, and a loop a critical link closes
meets itself metres apart. Solved all at once from there, the graph settles in a local
minimum with kinks where the loops close. Grown in order, every loop is closed while it is
short, and every new node starts from its parent's current estimate composed with the
replayed relative pose, so drift never builds up. A final batch Levenberg-Marquardt polishes
the whole graph.

While the graph grows, a node may be tied to nothing else yet (the first node of a rigid
group, a heading not yet seen): each node enters with a prior that says it is barely known
(`ENTRY_SIGMAS`), which keeps every partial system well posed and is dropped for the final
solve.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gtsam
import numpy as np

from fgloc.systems.locate3d.initialize import yaw_fit
from fgloc.systems.locate3d.rigidity import Determinacy

ENTRY_SIGMAS = np.array([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])  # rad, m
BATCHES = 50  # the graph grows in about this many updates
MIN_BATCH = 10
MAX_ITERATIONS = 100
RELATIVE_ERROR_TOL = 1e-3  # of the error: a thousandth of it is not worth an iteration


Factor = tuple[gtsam.NonlinearFactor, tuple[str, ...]]  # with the nodes it ties


def grown_order(state: Determinacy) -> tuple[list[str], dict[str, str]]:
    """Nodes in the order the rules placed them, and each one's parent (the first node its
    placement was computed from). Anchors come where a group reached them, not first: their
    positions are not a frame until a group holds two."""
    order: list[str] = []
    parent: dict[str, str] = {}
    seen: set[str] = set()
    for step in state.steps:
        if step.kind in ("seed", "place") and step.node not in seen:
            seen.add(step.node)
            order.append(step.node)
            if step.refs:
                parent[step.node] = step.refs[0]
    order += sorted(set(state.group_of) - seen)
    return order, parent


def grow_and_solve(
    factors: Sequence[Factor],
    anchor_priors: Sequence[Factor],
    start: Mapping[str, gtsam.Pose3],
    key_of: Mapping[str, int],
    state: Determinacy,
    anchors: Mapping[str, np.ndarray],
) -> tuple[gtsam.Values, int, bool]:
    """The solution of `factors` and `anchor_priors`, the iterations it took, and whether it
    had to be grown.

    First straight from `start`: where the links close enough loops, the relaxed start is
    already in the right basin, and a chi-square test of the fit says so. Where it is not
    (a tree-like plan, the drift of long chains), grown, in three stages: the network grown
    in its own frame (each anchored component held by its first node, the anchors' priors
    left out, so a heading carried wrongly into the group is not forced onto the anchors
    before the group is consistent); that solution turned about z and shifted onto all the
    anchors it holds (a Procrustes fit, well posed once the group spans them); then
    everything together from there. The better fit of the two is kept."""
    whole = list(factors) + list(anchor_priors)
    direct, iterations = polish(whole, values_of(start, key_of))
    if fits(whole, direct):
        return direct, iterations, False
    order, parent = grown_order(state)
    gauges = _stage_gauges(order, start, key_of, state)
    try:
        local = _grow(list(factors) + gauges, start, key_of, order, parent)
    except RuntimeError:  # a partial graph too poorly conditioned to eliminate
        return direct, iterations, False
    grown, more = polish(whole, _onto_anchors(local, key_of, state, anchors))
    best = grown if graph_error(whole, grown) < graph_error(whole, direct) else direct
    return best, iterations + more, True


FIT_SIGMAS = 5.0  # how far above its expected value the chi-square of a fit may be


def graph_error(factors: Sequence[Factor], values: gtsam.Values) -> float:
    return float(sum(f.error(values) for f, _ in factors))


def fits(factors: Sequence[Factor], values: gtsam.Values) -> bool:
    """Twice the graph's error is a chi-square with about as many degrees of freedom as it
    has residuals less its unknowns; a fit is believed within `FIT_SIGMAS` of that."""
    dims = max(sum(f.dim() for f, _ in factors) - 6 * values.size(), 1)
    return 2.0 * graph_error(factors, values) <= dims + FIT_SIGMAS * np.sqrt(2.0 * dims)


def _stage_gauges(
    order: list[str],
    start: Mapping[str, gtsam.Pose3],
    key_of: Mapping[str, int],
    state: Determinacy,
) -> list[Factor]:
    """A tight prior on the first node of each anchored component (the others have their
    reference group's gauge among the factors already)."""
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
    out: list[Factor] = []
    done: set[int] = set()
    for n in order:
        c = state.component_of[n]
        if c in state.anchored and c not in done:
            done.add(c)
            out.append((gtsam.PriorFactorPose3(key_of[n], start[n], tight), (n,)))
    return out


def _grow(
    factors: Sequence[Factor],
    start: Mapping[str, gtsam.Pose3],
    key_of: Mapping[str, int],
    order: list[str],
    parent: dict[str, str],
) -> dict[str, gtsam.Pose3]:
    rank = {n: k for k, n in enumerate(order)}
    entering: dict[int, list[gtsam.NonlinearFactor]] = {}
    for factor, nodes in factors:
        entering.setdefault(max(rank[n] for n in nodes), []).append(factor)
    isam = gtsam.ISAM2(_isam_params())
    entry = gtsam.noiseModel.Diagonal.Sigmas(ENTRY_SIGMAS)
    current: dict[str, gtsam.Pose3] = {}
    size = max(MIN_BATCH, len(order) // BATCHES)
    for first in range(0, len(order), size):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k, n in enumerate(order[first : first + size], start=first):
            guess = _guess(n, parent.get(n), start, current)
            current[n] = guess
            values.insert(key_of[n], guess)
            graph.add(gtsam.PriorFactorPose3(key_of[n], guess, entry))
            for factor in entering.get(k, []):
                graph.add(factor)
        isam.update(graph, values)
        estimate = isam.calculateEstimate()
        for n in order[: first + size]:
            current[n] = estimate.atPose3(key_of[n])
    return current


def values_of(poses: Mapping[str, gtsam.Pose3], key_of: Mapping[str, int]) -> gtsam.Values:
    """Poses by node as GTSAM values under the nodes' keys."""
    values = gtsam.Values()
    for n, pose in poses.items():
        values.insert(key_of[n], pose)
    return values


def _onto_anchors(
    poses: dict[str, gtsam.Pose3],
    key_of: Mapping[str, int],
    state: Determinacy,
    anchors: Mapping[str, np.ndarray],
) -> gtsam.Values:
    """Each anchored component turned about z and shifted onto its anchors."""
    by_component: dict[int, list[str]] = {}
    for a in sorted(anchors):
        if a in poses:
            by_component.setdefault(state.component_of[a], []).append(a)
    moves = {c: _fit(poses, members, anchors) for c, members in by_component.items()}
    values = gtsam.Values()
    for n, pose in poses.items():
        move = moves.get(state.component_of[n])
        values.insert(key_of[n], move.compose(pose) if move is not None else pose)
    return values


def _fit(
    poses: dict[str, gtsam.Pose3], held: list[str], anchors: Mapping[str, np.ndarray]
) -> gtsam.Pose3:
    src = np.array([poses[a].translation() for a in held])
    dst = np.array([anchors[a] for a in held])
    yaw = yaw_fit(src - src.mean(axis=0), dst - dst.mean(axis=0)) if len(held) >= 2 else 0.0
    turn = gtsam.Rot3.Yaw(yaw)
    return gtsam.Pose3(turn, dst.mean(axis=0) - turn.rotate(src.mean(axis=0)))


def polish(factors: Sequence[Factor], values: gtsam.Values) -> tuple[gtsam.Values, int]:
    graph = gtsam.NonlinearFactorGraph()
    for factor, _ in factors:
        graph.add(factor)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    params.setRelativeErrorTol(RELATIVE_ERROR_TOL)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    return optimizer.optimize(), optimizer.iterations()


def _guess(
    n: str,
    parent: str | None,
    start: Mapping[str, gtsam.Pose3],
    current: Mapping[str, gtsam.Pose3],
) -> gtsam.Pose3:
    """Where n enters: its parent's current pose composed with the replayed relative pose."""
    if parent is None or parent not in current:
        return start[n]
    return current[parent].compose(start[parent].between(start[n]))


def _isam_params() -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.relinearizeSkip = 1
    params.setRelinearizeThreshold(0.01)
    return params
