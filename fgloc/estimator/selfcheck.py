"""The online tracker's self-check: is each node's state still consistent with its ranges?

Every range a node takes is tested against the node's prediction before it goes in: its
innovation (measured minus predicted distance) over the innovation's own sigma (the range's
and the prediction's) is a whitened residual, N(0, 1) while the node's state and covariance
are right. NLOS and gross outliers only ever lengthen a range, so the test looks at the
short side alone: a range shorter than predicted is what a node that is somewhere else (a
motion model too tight for it, a wrong entry, a jump) shows on the links that point away from
where it really is. Over a window (`selfcheck.window_s`) the statistic

    T = 2 * mean(min(min(z, 0), clip)^2)

is a chi-square per degree of freedom of that side, 1 for a consistent node (its Gaussian
expectation: half the ranges, each E[z^2 | z < 0] = 1); the clip keeps one multipath range
from deciding. Measured on the noise families (`fgloc.world.noise`, typical seeds 1-5, 60 s):
a consistent node's largest T over a run is 0.4-3.2 (nlos-iid, nlos-episodes the highest),
a node under a motion model a hundred times too tight 12-19; `level` 6 sits between.

A node that fails is re-entered (`reenter`): its chain is dropped, and it waits as a pending
node with its ranges of the last aperture (`init.aperture_s`) already buffered, so the next
entry attempt solves from its recent data and not from its stale state. The event is
counted, its reason kept in the node's status (`status.json`: `self_checks`, `self_check`),
and the node's motion noise is raised for its new chain by the statistic squared (at least
`q_scale`): a model that lost it once is taken as too tight for it, by as much as its
innovations say (the evidence, not its drifting estimate, decides).
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.config import SelfCheckConfig
from fgloc.core.records import Range, Record
from fgloc.core.results import RangeResidual
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.pending import PendingNode
from fgloc.estimator.policy import Host

COUNT = "self-check: nodes re-entered (inconsistent with their ranges)"


@dataclass(frozen=True)
class Inconsistency:
    """A node that failed the self-check at `t`: its statistic over `ranges` ranges."""

    node_id: str
    t: float
    statistic: float
    ranges: int
    window_s: float

    def reason(self) -> str:
        return (
            f"self-check: range innovations {self.statistic:.1f}x their expected spread over "
            f"{self.window_s:g} s ({self.ranges} ranges); re-entered from its recent ranges"
        )


class SelfCheck:
    """Per node, the whitened short-side innovations of a window, and its recent ranges."""

    def __init__(self, config: SelfCheckConfig, aperture_s: float) -> None:
        self.config = config
        self.aperture_s = aperture_s
        # node -> (t, clipped squared short-side innovation, the other end)
        self._z: dict[str, deque[tuple[float, float, str]]] = defaultdict(deque)
        self._recent: dict[str, deque[Range]] = defaultdict(deque)
        self.events: list[tuple[str, float]] = []  # (node, t) of every re-entry
        self.q_scale: dict[str, float] = {}  # node -> its motion noise's multiplier

    def keep(self, records: Sequence[Record], own: Callable[[str], bool]) -> None:
        """The round's ranges, per node of this graph, for a re-entry from recent data."""
        for rec in records:
            if isinstance(rec, Range):
                for node_id in (rec.a, rec.b):
                    if own(node_id):
                        self._recent[node_id].append(rec)

    def observe(self, residuals: Iterable[RangeResidual], tracked: Callable[[str], bool]) -> None:
        """The round's ranges between tracked ends, those gated out among them (a node far
        off has its ranges gated: they are the evidence)."""
        clip2 = self.config.clip**2
        for r in residuals:
            if r.innovation_m is None or not r.innovation_sigma_m:
                continue
            z = min(r.innovation_m / r.innovation_sigma_m, 0.0)
            u = min(z * z, clip2)
            for node_id, other in ((r.a, r.b), (r.b, r.a)):
                if tracked(node_id):
                    self._z[node_id].append((r.t, u, other))

    def inconsistent(
        self, now: float, tracking_since: dict[str, float], tracked: Iterable[str]
    ) -> Inconsistency | None:
        """The tracked node whose statistic is the highest above `level`, if any: one a
        round, so that a node far off does not take its neighbours with it (their windows
        lose its ranges when it is re-entered)."""
        cfg = self.config
        self._expire(now)
        worst: Inconsistency | None = None
        for node_id in sorted(tracked):
            window = self._z.get(node_id)
            since = tracking_since.get(node_id, now)
            if not window or len(window) < cfg.min_ranges:
                continue
            if not elapsed_reaches(since, now, cfg.settle_s) or window[0][0] < since:
                continue
            statistic = 2.0 * float(np.mean([u for _, u, _ in window]))
            if statistic > cfg.level and (worst is None or statistic > worst.statistic):
                worst = Inconsistency(node_id, now, statistic, len(window), cfg.window_s)
        return worst

    def _expire(self, now: float) -> None:
        for window in self._z.values():
            while window and elapsed_exceeds(window[0][0], now, self.config.window_s):
                window.popleft()
        for recent in self._recent.values():
            while recent and elapsed_exceeds(recent[0].t, now, self.aperture_s):
                recent.popleft()

    def forget(self, node_id: str) -> None:
        """A node re-entered: its window starts afresh, and its neighbours' lose its ranges."""
        self._z.pop(node_id, None)
        for node, window in self._z.items():
            if any(other == node_id for *_, other in window):
                self._z[node] = deque(e for e in window if e[2] != node_id)

    def recent(self, node_id: str) -> list[Range]:
        return list(self._recent.get(node_id, ()))


def reenter(
    host: Host,
    found: Inconsistency,
    recent: list[Range],
    sigma_of: Callable[[str], float],
    sigma_m: Callable[[Range], float],
) -> None:
    """Drop the node's chain and make it pending (its motion noise raised), its recent
    ranges to tracked nodes buffered for its next entry attempt (`sigma_of`: a tracked
    end's position sigma; `sigma_m`: a range's own sigma as the frontend takes it)."""
    node_id = found.node_id
    # its motion noise raised each time by what the statistic measured, squared: T is the
    # short side's variance over its expected, an estimate of how much too tight the
    # prediction was that runs low (the range's own sigma shares its denominator, the solve
    # has taken part of the error into the state, the clip caps it; by T alone a model
    # 1000x too tight stayed 10x too tight after two events, seed 1); `q_scale` at least.
    # Its stillness window forgotten.
    raise_by = max(host.config.selfcheck.q_scale, found.statistic) ** 2
    scale = host.motion_scale.get(node_id, 1.0) * raise_by
    host.motion_scale[node_id] = scale
    node = reopen(host, node_id, found.t, found.reason())
    for rec in recent:
        other = rec.b if rec.a == node_id else rec.a
        if other == node_id or not host.builder.has(other):
            continue
        sigma, sigma_other = sigma_m(rec), sigma_of(other)
        c = host.builder.predict(other, rec.t)
        node.ranges.append((rec.t, other, c, float(np.hypot(sigma, sigma_other)), sigma_other, rec))
    host.status[node_id].self_check = {
        "t": round(found.t, 3),
        "statistic": round(found.statistic, 2),
        "ranges": found.ranges,
        "reason": found.reason(),
    }
    host.counts[COUNT] += 1


def reopen(host: Host, node_id: str, t: float, reason: str) -> PendingNode:
    """A tracked node found wrong enters afresh: its chain dropped (every plug-in told), its
    stillness window forgotten, pending from `t` with `reason` in its status, counted as one
    of its self-checks. The caller fills the returned node with what it may enter from."""
    host.stillness.forget(node_id)
    host.builder.drop_chain(node_id)
    for plugin in host.plugins:
        plugin.retire(node_id)
    node = PendingNode(node_id, t)
    host.pending[node_id] = node
    st = host.status[node_id]
    st.state, st.reason = "pending", reason
    st.self_checks += 1
    return node
