"""The offline smoother's final solve: the whole graph by Levenberg-Marquardt, with the robust
weight of every interpolated range taken again at each solution (iteratively reweighted least
squares), until the weights settle (the smoother then takes its marginals).

The causal pass (`batch.py`) weighed each interpolated range once, against a prediction; its
factors cannot carry a kernel (GTSAM's interpolation factors take none), so without this step
a range that arrived during a turn stays shunned and an NLOS range that came early stays in.
Ranges that land on a keyframe carry their (symmetric) Huber kernel in the factor, and LM
re-weighs them at each iteration itself; the asymmetric kernel reaches the interpolated ones
only (most of a log's ranges).

The kernel on a range's residual at the smoothed solution is the range's own sigma: the
solution's uncertainty is small next to it once all the data are in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from factors import RangeEnd, end_position
from fgloc.estimator.delta import Reweighable

WeightFn = Callable[[float, float], float]  # (residual m, sigma m) -> weight in (0, 1]
SETTLED_RATIO = 1.25  # a weight within this factor of its factor's is left as it is
MIN_WEIGHT = 1e-4  # keeps a factor's sigma finite


@dataclass
class Refined:
    values: gtsam.Values
    graph: gtsam.NonlinearFactorGraph
    passes: int  # LM solves
    reweighed: int  # factors replaced, over all passes
    items: list[Reweighable]  # with the weights their factors now carry


def refine(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    reweighable: Sequence[Reweighable],
    weight_of: WeightFn,
    max_passes: int,
) -> Refined:
    """Solve `graph` from `initial` by LM; re-weigh the `reweighable` factors (each one's
    `index` is its place in `graph`) at the solution and solve again, up to `max_passes`
    solves or until no weight moves by more than `SETTLED_RATIO`. `graph` is modified."""
    items = list(reweighable)
    values = lm_solve(graph, initial)
    passes, reweighed = 1, 0
    while passes < max_passes:
        changed = _reweigh(graph, values, items, weight_of)
        reweighed += changed
        if not changed:
            break
        values = lm_solve(graph, values)
        passes += 1
    return Refined(values, graph, passes, reweighed, items)


def lm_solve(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> gtsam.Values:
    """One Levenberg-Marquardt solve of `graph` from `initial` (the final solve's settings)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(30)
    params.setRelativeErrorTol(1e-6)
    params.setAbsoluteErrorTol(1e-9)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def _reweigh(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    items: list[Reweighable],
    weight_of: WeightFn,
) -> int:
    """Replace, in place, the factor of every item whose weight has moved; returns how many."""
    changed = 0
    for n, item in enumerate(items):
        ends = [end_at(e, values) for e in (item.end_a, item.end_b)]
        if ends[0] is None or ends[1] is None:
            continue
        residual = item.range_m - item.offset_m - float(np.linalg.norm(ends[0] - ends[1]))
        weight = max(weight_of(residual, item.sigma_m), MIN_WEIGHT)
        if max(weight / item.weight, item.weight / weight) <= SETTLED_RATIO:
            continue
        graph.replace(item.index, item.build(weight, item.offset_m, item.sigma_m))
        items[n] = replace(item, weight=weight)
        changed += 1
    return changed


def end_at(end: RangeEnd, values: gtsam.Values) -> np.ndarray | None:
    """A range end's position at the range's time, or None if it is not in `values`."""
    return end_position(end, {k: values.atPoint3(k) for k in end.keys if values.exists(k)})
