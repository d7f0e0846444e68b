"""Every node's hop (TrackIO §3.2), each round, from who heard whom.

A node is hop 1 when a UAV (a node with absolute fixes) ranged it, hop 2 when it was ranged
only by hop1 nodes, and so on: a breadth-first search over the links that completed a range
in the last `window_s`, from the UAVs. Anchors (ground beacons) are heard by the UAV but pass
nothing on; they get no hop. The window covers the piggyback delay of §3.3 (a hop2 range
reaches the station one round after it was taken, a hop3 range two), so a node is not
demoted for a round by the protocol's own delay.

A node whose hop changes is counted each time: one that flaps every round (a link at the
edge of its reach) is reported, never an error.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

from fgloc.core.records import Anchor, Estimate, Fix, Range, Record, record_time
from fgloc.core.results import NodeStatus


@dataclass
class HopEstimator:
    window_s: float = 0.5
    _links: deque[tuple[float, str, str]] = field(default_factory=deque)
    hops: dict[str, int] = field(default_factory=dict)
    changes: Counter[str] = field(default_factory=Counter)

    def heard(self, t_s: float, a: str, b: str) -> None:
        """A range between `a` and `b` measured at `t_s` (any order of arrival)."""
        self._links.append((t_s, a, b))

    def update(self, now_s: float, sources: set[str], anchors: set[str]) -> dict[str, int]:
        """The hops at `now_s`: links older than the window are forgotten; nodes heard by
        nobody in it keep no hop."""
        self._links = deque(x for x in self._links if x[0] >= now_s - self.window_s)
        neighbours: dict[str, set[str]] = {}
        for _, a, b in self._links:
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
        found = _breadth_first(neighbours, sources & neighbours.keys(), anchors)
        for node, hop in found.items():
            if node in self.hops and self.hops[node] != hop:
                self.changes[node] += 1
        self.hops = found
        return found


def _breadth_first(
    neighbours: dict[str, set[str]], sources: set[str], anchors: set[str]
) -> dict[str, int]:
    hop: dict[str, int] = {}
    frontier = sorted(sources)
    seen = set(sources)
    level = 0
    while frontier:
        level += 1
        nxt: list[str] = []
        for node in frontier:
            for other in sorted(neighbours.get(node, ())):
                if other in seen or other in anchors:
                    continue
                seen.add(other)
                hop[other] = level
                nxt.append(other)
        frontier = nxt
    return hop


@dataclass
class RoundHops:
    """A tracker's hops: fed every round's records, it knows the UAVs (nodes with fixes) and
    the anchors, and writes each estimate's `hop` (an optional estimate field)."""

    estimator: HopEstimator = field(default_factory=HopEstimator)
    sources: set[str] = field(default_factory=set)
    anchors: set[str] = field(default_factory=set)

    def update(self, records: Iterable[Record], now_s: float) -> dict[str, int]:
        for r in records:
            if isinstance(r, Range):
                self.estimator.heard(r.t, r.a, r.b)
            elif isinstance(r, Fix):
                self.sources.add(r.id)
            elif isinstance(r, Anchor):
                self.anchors.add(r.id)
        return self.estimator.update(now_s, self.sources, self.anchors)

    def annotate(self, estimates: Sequence[Estimate]) -> list[Estimate]:
        """The estimates with their node's hop this round (UAVs: 0; unheard: none)."""
        hops = self.estimator.hops
        out = []
        for e in estimates:
            hop = 0 if e.id in self.sources else hops.get(e.id)
            out.append(e if hop is None else replace(e, extra=e.extra | {"hop": hop}))
        return out

    def status(self, statuses: Iterable[NodeStatus]) -> None:
        """Each node's current hop and how often it changed, into its status."""
        for st in statuses:
            hop = 0 if st.node_id in self.sources else self.estimator.hops.get(st.node_id)
            st.hop, st.hop_changes = hop, self.estimator.changes[st.node_id]


def hops_offline(
    records: Sequence[Record], estimates: Sequence[Estimate], window_s: float, round_s: float
) -> tuple[RoundHops, list[Estimate]]:
    """The hops of a whole log, round by round (rounds of `round_s`), each estimate with the
    hop of its node at its round's end (as `fgloc track` would have written it)."""
    hops = RoundHops(HopEstimator(window_s))
    untimed = [r for r in records if record_time(r) is None]
    timed = sorted(
        (r for r in records if record_time(r) is not None), key=lambda r: record_time(r) or 0.0
    )
    hops.update(untimed, -float("inf"))
    t0 = (record_time(timed[0]) or 0.0) if timed else 0.0  # rounds from the first record
    by_round: dict[int, list[int]] = {}
    for n, e in enumerate(estimates):
        by_round.setdefault(int((e.t - t0) // round_s), []).append(n)
    out = list(estimates)
    i = 0
    for k in sorted(by_round):
        end = t0 + (k + 1) * round_s
        j = i
        while j < len(timed) and (record_time(timed[j]) or 0.0) < end:
            j += 1
        hops.update(timed[i:j], end)
        i = j
        members = by_round[k]
        for n, e in zip(members, hops.annotate([estimates[n] for n in members]), strict=True):
            out[n] = e
    return hops, out
