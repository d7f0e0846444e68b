"""The hypotheses of a node that ranges anchors only (`anchored.py`): one solution each, its
NLOS mixture's rounds, its height bounds, the score two solutions are compared by, and the
mirror's report."""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.estimator.anchoredgraph import (
    Plane,
    PointRows,
    points_of,
    range_residuals,
    solve_bounded,
)
from fgloc.estimator.batchnlos import MixtureFit, fit_mixture

AMBIGUOUS_P = 0.01  # a mirror more likely than this: the node is ambiguous
MIXTURE_ROUNDS = 12  # solves with the NLOS mixture refitted between them, at most
WEIGHTS_SETTLED = 0.02  # ... until no range's weight moves by this much
EM_TOL = 1e-4  # LM's relative tolerance in those rounds (the weights move on anyway)


@dataclass
class Hypothesis:
    """One solution: its graph, values, bound states, the graph's row groups, the ranges'
    weights (None: Huber) and mixture, and its score (the graph's cost, its ranges' part the
    NLOS mixture's negative log-likelihood) with the bounds and without."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    bounds: dict[int, float]
    labels: np.ndarray
    weights: np.ndarray | None
    mixture: MixtureFit | None
    cost: float
    free_cost: float

    def points(self, n: int) -> np.ndarray:
        return points_of(self.values, n)


def free_solution(
    rows: PointRows,
    points: np.ndarray,
    config: EstimatorConfig,
    scales: np.ndarray,
    solved: gtsam.Values | None,
    weights: np.ndarray | None = None,
) -> Hypothesis:
    """Solved without the bounds; with `anchored.nlos`, the NLOS mixture refitted and the
    graph solved again at its weights until no weight moves by WEIGHTS_SETTLED (at most
    MIXTURE_ROUNDS)."""
    n = len(rows.times)
    unbounded: tuple[float | None, float | None] = (None, None)
    graph, values, bounds, labels = solve_bounded(
        rows, points, config, scales, unbounded, solved, weights
    )
    mixture = None
    for _ in range(MIXTURE_ROUNDS if config.anchored.nlos else 0):
        mixture = _mixture(rows, values, config, scales)
        settled = weights is not None and bool(
            np.max(np.abs(mixture.weights - weights)) < WEIGHTS_SETTLED
        )
        weights = mixture.weights
        if settled:
            break
        graph, values, bounds, labels = solve_bounded(
            rows, points_of(values, n), config, scales, unbounded, values, weights, EM_TOL
        )
    cost = _score(rows, graph, values, config, scales, weights)
    return Hypothesis(graph, values, bounds, labels, weights, mixture, cost, cost)


def bounded(
    h: Hypothesis,
    rows: PointRows,
    config: EstimatorConfig,
    scales: np.ndarray,
    z_bounds: tuple[float | None, float | None],
) -> Hypothesis:
    """The solution again with the height bounds in the graph (at its weights)."""
    if z_bounds == (None, None):
        return h
    n = len(rows.times)
    graph, values, bounds, labels = solve_bounded(
        rows, h.points(n), config, scales, z_bounds, h.values, h.weights
    )
    cost = _score(rows, graph, values, config, scales, h.weights)
    return Hypothesis(graph, values, bounds, labels, h.weights, h.mixture, cost, h.free_cost)


def _mixture(
    rows: PointRows, values: gtsam.Values, config: EstimatorConfig, scales: np.ndarray
) -> MixtureFit:
    r = range_residuals(rows, values, config.anchored.calibrate)
    return fit_mixture(r, rows.sigma * scales[1], rows.anchor, rows.t, config.nlos)


def _score(
    rows: PointRows,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    config: EstimatorConfig,
    scales: np.ndarray,
    weights: np.ndarray | None,
) -> float:
    """The graph's cost at `values`; with `weights`, its ranges' weighted squares replaced by
    the NLOS mixture's negative log-likelihood of their residuals (the weights are the
    mixture's own: comparing weighted costs would favour a solution that calls more ranges
    NLOS)."""
    total = float(graph.error(values))
    if weights is None:
        return total
    r = range_residuals(rows, values, config.anchored.calibrate)
    s = rows.sigma * scales[1]
    weighted = 0.5 * float(np.sum((r / np.round(s / np.sqrt(weights), 6)) ** 2))
    return total - weighted + fit_mixture(r, s, rows.anchor, rows.t, config.nlos).nll


def mirror_report(
    plane: Plane,
    best: Hypothesis,
    other: Hypothesis,
    p_best: np.ndarray,
    p_other: np.ndarray,
    one: bool,
    z_bounds: tuple[float | None, float | None],
) -> dict[str, object]:
    """status.json's `mirror`: each side's median height off the plane, cost and probability;
    what decided (`ranges`, `region`, or nothing yet: ambiguous)."""

    def prob(delta: float) -> float:
        return 1.0 / (1.0 + math.exp(min(delta, 700.0)))

    d_free = other.free_cost - best.free_cost  # negative: the bounds overturned the ranges
    p_mirror = 0.0 if one else prob(other.cost - best.cost)
    decided = "ranges" if one or (d_free > 0 and prob(d_free) <= AMBIGUOUS_P) else None
    if decided is None and p_mirror <= AMBIGUOUS_P:
        decided = "region"

    def side(h: Hypothesis, p: np.ndarray, prob_h: float) -> dict[str, object]:
        off = float(np.median(plane.side(p)))
        return {
            "side": "above" if off >= 0 else "below",
            "median_off_plane_m": round(off, 3),
            "cost": round(h.cost, 2),
            "p": round(prob_h, 4),
            "states_at_a_bound": len(h.bounds),
        }

    return {
        "plane": {
            "normal": [round(float(v), 4) for v in plane.normal],
            "rms_m": round(plane.rms_m, 4),
        },
        "hypotheses": [side(best, p_best, 1.0 - p_mirror)]
        + ([] if one else [side(other, p_other, p_mirror)]),
        "one_solution": one,
        "decided_by": decided,
        "ambiguous": decided is None,
        "height_bounds": list(z_bounds),
    }
