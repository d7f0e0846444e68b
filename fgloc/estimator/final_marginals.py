"""The offline smoother's covariances: the marginals of its final solution, at each node's
keyframes `covariance_every_s` apart (every keyframe takes the nearest one).

They come from one Bayes tree of the whole graph, eliminated in time order (anchors last):
the tree is then a path along the log whose cliques span a few keyframes of every node.
COLAMD's order, on these graphs, grows the cliques with the log, so each marginal cost more
the longer the log (quadratic in all). The marginals are asked from the end of the log
backwards, so each finds its parent's separator marginal already cached: no recursion down
a long path, and the same cost per key at any length.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence

import gtsam
import numpy as np

from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.biases import BiasChain
from fgloc.estimator.chains import Chain, Keyframe


def picks(chain: Chain, every_s: float) -> list[Keyframe]:
    """The keyframes of `chain` whose marginals are taken: `every_s` apart."""
    picked: list[Keyframe] = []
    for kf in chain.keyframes:
        if not picked or elapsed_reaches(picked[-1].t, kf.t, every_s):
            picked.append(kf)
    return picked


def time_ordering(
    graph: gtsam.NonlinearFactorGraph, chains: Sequence[Chain], biases: Iterable[BiasChain]
) -> gtsam.Ordering:
    """Every variable of `graph` in the order of its time (keyframes, fix biases), those
    without one (anchors) last."""
    times: dict[int, float] = {}
    for chain in chains:
        for kf in chain.keyframes:
            for key in (kf.key_p, kf.key_v, *kf.externals):
                times.setdefault(key, kf.t)
    for bias in biases:
        for t, key in bias.steps:
            times.setdefault(key, t)
    ordering = gtsam.Ordering()
    for key in sorted(graph.keyVector(), key=lambda k: (k not in times, times.get(k, 0.0), k)):
        ordering.push_back(key)
    return ordering


def final_tree(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    ordering: gtsam.Ordering,
    counts: Counter[str],
) -> gtsam.GaussianBayesTree:
    """The Bayes tree of `graph` linearised at `values`, eliminated in `ordering` (its
    marginals are `gtsam.Marginals`'s): by Cholesky, or, where that meets a nearly
    indeterminate pivot (met on a 300 s log in time order, where COLAMD's order passed), by
    QR on the square-root information (ten times slower; counted); RuntimeError if both
    fail."""
    linear = graph.linearize(values)
    try:
        return linear.eliminateMultifrontal(ordering)
    except RuntimeError:
        counts["final marginals: by QR (Cholesky met an indeterminate pivot)"] += 1
        return linear.eliminateMultifrontal(ordering, gtsam.EliminateQR)


class FinalMarginals:
    """The marginals of the final solution `values` of `graph` at every chain's picked
    keyframes, taken at once (RuntimeError if the system is indeterminate as a whole);
    `covariance(key)` of one keyframe, None where it fails near that key (counted)."""

    def __init__(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        chains: Sequence[Chain],
        biases: Iterable[BiasChain],
        every_s: float,
        counts: Counter[str],
    ) -> None:
        self._counts = counts
        self.tree = final_tree(graph, values, time_ordering(graph, chains, biases), counts)
        self.cache: dict[int, np.ndarray] = {}
        picked = sorted((kf.t, kf.key_p) for chain in chains for kf in picks(chain, every_s))
        for _, key in reversed(picked):  # root first
            try:
                self.cache[key] = np.asarray(self.tree.marginalCovariance(key))
            except RuntimeError:  # indeterminate near this key: asked again, and counted
                continue

    def covariance(self, key: int) -> np.ndarray | None:
        if key in self.cache:
            return self.cache[key]
        try:
            return np.asarray(self.tree.marginalCovariance(key))
        except RuntimeError:  # indeterminate near this key (the tree eliminates lazily)
            self._counts["marginals of the final solve unavailable (keys)"] += 1
            return None
