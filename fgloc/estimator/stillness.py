"""Is each indoor node standing still? Decided on its ranges, not on its own estimate.

A node's state is a position and a velocity joined by a constant-velocity prior. A node that
stands still but is ranged by one UAV sweeping a line has a velocity its ranges barely
observe: NLOS excess and the UAV's GPS error move it, the position integrates it, and every
node the UAV ranges drifts the same way (common-mode errors of 1-4 m along the flight line
that come and go, measured on nlos-iid seed 11). Its motion noise, grown with that velocity,
then forgets what its old ranges said. Nothing in a constant-velocity model says the velocity
is zero; the evidence for it is in the ranges.

So every `stillness.every_s`, for each tracked indoor node, its ranges of the last
`stillness.window_s` (the other ends where the graph now puts them) are fitted twice, static
and constant-velocity, and compared as at entry (`initialize.static_or_moving`: moving only if
it fits better by `init.moving_delta_cost`). A still node's new keyframes carry a
zero-velocity prior (`sigma_v_mps`, native `PriorFactorPoint3`) and the still motion noise
(`graph.GraphBuilder`); a moving one's, the speed-dependent noise as before. Decisions are
taken in sorted node order; `status.json` counts the switches.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Callable

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.initialize import Aperture, static_or_moving

COUNT_STILL = "stillness: nodes found still (zero-velocity prior on)"
COUNT_MOVING = "stillness: nodes found moving (zero-velocity prior off)"


class Stillness:
    """Per node, the ranges of a window (time, other end, range, sigma), and the decisions."""

    def __init__(self, config: EstimatorConfig, builder: GraphBuilder) -> None:
        self.config = config
        self.builder = builder
        # node -> (time, the other end where the graph put it then, range, sigma)
        self._ranges: dict[str, deque[tuple[float, np.ndarray, float, float]]] = defaultdict(deque)
        self._decided: dict[str, float] = {}  # node -> when it was last decided

    def keep(
        self,
        t: float,
        a: str,
        b: str,
        range_m: float,
        sigma_m: float,
        sigma_of: Callable[[str], float],
    ) -> None:
        """A range between two tracked ends that went into the graph, with each end where
        the graph predicts it now (older keyframes leave the window: no later look-up)."""
        if not self.config.stillness.enabled:
            return
        for node_id, other in ((a, b), (b, a)):
            c = self.builder.predict(other, t)
            self._ranges[node_id].append((t, c, range_m, float(np.hypot(sigma_m, sigma_of(other)))))

    def decide(
        self,
        now: float,
        indoor: Callable[[str], bool],
        counts: dict[str, int],
    ) -> None:
        """Take the decision again for every tracked indoor node whose last one is
        `every_s` old; a node without enough ranges in its window is taken as moving."""
        cfg = self.config.stillness
        if not cfg.enabled:
            return
        for node_id in sorted(self.builder.chains):
            if not indoor(node_id):
                continue
            last = self._decided.get(node_id)
            if last is not None and not elapsed_reaches(last, now, cfg.every_s):
                continue
            self._decided[node_id] = now
            chain = self.builder.chains[node_id]
            still = self._still(node_id, now)
            if still != chain.still:
                counts[COUNT_STILL if still else COUNT_MOVING] += 1
                chain.still = still

    def _still(self, node_id: str, now: float) -> bool:
        window = self._ranges[node_id]
        while window and elapsed_exceeds(window[0][0], now, self.config.stillness.window_s):
            window.popleft()
        if len(window) < self.config.stillness.min_ranges:
            return False
        t, c, r, s = (np.array(x) for x in zip(*window, strict=True))
        ap = Aperture(t, c, r, s)
        z = float(self.builder.predict(node_id, now)[2])
        t_ref = float(0.5 * (t.min() + t.max()))
        still, moving, moves = static_or_moving(ap, t_ref, z, self.config.init)
        # still only when both fits exist and the moving one explains no more
        return still is not None and moving is not None and not moves

    def forget(self, node_id: str) -> None:
        """A node left (or re-entered): its next chain is decided afresh."""
        self._ranges.pop(node_id, None)
        self._decided.pop(node_id, None)
