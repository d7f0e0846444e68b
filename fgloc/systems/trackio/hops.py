"""Every node's hop (TrackIO §3.2), each round, from who heard whom.

A node is hop 1 when a UAV (a node with absolute fixes) ranged it, hop 2 when it was ranged
only by hop1 nodes, and so on: a breadth-first search, from the UAVs, over the links that
are alive. Anchors (ground beacons) are heard by the UAV but pass nothing on; they get no
hop.

A link is alive while its silence is one it would keep while still in reach, by two
estimates of how it drops out (the more lenient decides):

- rounds missed independently: its share of rounds it completes a range in (its delivery
  rate p, an exponentially weighted mean over about `RATE_ROUNDS` rounds); a link in reach
  is silent for s rounds with chance (1 - p)^s. The rate is the one measured up to the
  link's last range: silence does not lower it, else a dying link would be kept ever longer;
- in bursts (NLOS, a body in the way, a protocol slot lost for a while): the mean length L
  of its last silences that ended with the link heard again (those up to `BURST_CAP_S`:
  longer ones are absences, not the link's flutter); a silence ends in the next round with
  chance 1/L, so it lasts s more rounds with chance (1 - 1/L)^s.

It is taken as gone once the chance falls below `miss_p`. So a link at the edge of its
reach, heard one round in two or a second in two, is not dropped by every silence it has
come back from (before, with a fixed window of two or three rounds, such a node flapped
between hop1 and hop2 18-25 times a node-minute), and a link heard every round is dropped
after a round or two of silence. A link heard within
`window_s` is alive whatever its rate: the window covers the piggyback delay of §3.3 (a
hop2 range reaches the station one round after it was taken, a hop3 range two), so a node
is not demoted for a round by the protocol's own delay.

A node whose hop changes is counted each time, never an error.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from fgloc.core.records import Anchor, Estimate, Fix, Range, Record, record_time
from fgloc.core.results import NodeStatus

RATE_ROUNDS = 10  # the delivery rate's memory, rounds
NEW_LINK_RATE = 0.5  # a link's rate before it has a record: as likely heard as not
BURST_CAP_S = 5.0  # a longer silence that ends is an absence, not a burst of the link's
BURST_MEMORY = 0.3  # weight of the latest silence in the mean burst length


@dataclass
class HopEstimator:
    window_s: float = 0.5
    miss_p: float = 0.01  # a link in reach is this unlikely to be silent so long
    hops: dict[str, int] = field(default_factory=dict)
    changes: Counter[str] = field(default_factory=Counter)
    _new: list[tuple[float, str, str]] = field(default_factory=list)
    _last: dict[tuple[str, str], float] = field(default_factory=dict)  # last range's time
    _rate: dict[tuple[str, str], float] = field(default_factory=dict)  # now
    _rate_heard: dict[tuple[str, str], float] = field(default_factory=dict)  # at last range
    _burst_s: dict[tuple[str, str], float] = field(default_factory=dict)  # mean silence
    _period_s: float | None = None  # between updates (a round), measured
    _now_s: float | None = None

    def heard(self, t_s: float, a: str, b: str) -> None:
        """A range between `a` and `b` measured at `t_s` (any order of arrival)."""
        self._new.append((t_s, a, b))

    def update(self, now_s: float, sources: set[str], anchors: set[str]) -> dict[str, int]:
        """The hops at `now_s` over the links alive then; nodes on none keep no hop."""
        if not np.isfinite(now_s):  # before the first round (untimed records): no round
            self._new.clear()
            return self.hops
        if self._now_s is not None and now_s > self._now_s:
            step = now_s - self._now_s
            self._period_s = step if self._period_s is None else 0.9 * self._period_s + 0.1 * step
        self._now_s = now_s
        this_round: set[tuple[str, str]] = set()
        for t, a, b in sorted(self._new):
            link = (a, b) if a <= b else (b, a)
            this_round.add(link)
            gap = t - self._last.get(link, t)
            if self.window_s < gap <= BURST_CAP_S:
                old = self._burst_s.get(link, gap)
                self._burst_s[link] = (1.0 - BURST_MEMORY) * old + BURST_MEMORY * gap
            self._last[link] = max(t, self._last.get(link, t))
        self._new.clear()
        alpha = 1.0 / RATE_ROUNDS
        neighbours: dict[str, set[str]] = {}
        for link in sorted(self._last):
            rate = self._rate.get(link, NEW_LINK_RATE)
            rate = (1.0 - alpha) * rate + alpha * float(link in this_round)
            self._rate[link] = rate
            if link in this_round:
                self._rate_heard[link] = rate
            if self._alive(link, now_s):
                a, b = link
                neighbours.setdefault(a, set()).add(b)
                neighbours.setdefault(b, set()).add(a)
            elif now_s - self._last[link] > 10 * self.window_s + 600.0 * (self._period_s or 0.0):
                self._forget(link)
        found = _breadth_first(neighbours, sources & neighbours.keys(), anchors)
        for node, hop in found.items():
            if node in self.hops and self.hops[node] != hop:
                self.changes[node] += 1
        self.hops = found
        return found

    def _alive(self, link: tuple[str, str], now_s: float) -> bool:
        silent_s = now_s - self._last[link]
        if silent_s <= self.window_s:
            return True
        if self._period_s is None or self._period_s <= 0:
            return False
        p = min(max(self._rate_heard.get(link, NEW_LINK_RATE), 0.01), 0.99)
        rounds = silent_s / self._period_s
        if rounds * np.log1p(-p) > np.log(self.miss_p):
            return True
        burst = self._burst_s.get(link)
        if burst is None:
            return False
        ends = min(self._period_s / burst, 0.99)  # a silence's chance to end each round
        more = max(silent_s - self.window_s, 0.0) / self._period_s
        return bool(more * np.log1p(-ends) > np.log(self.miss_p))

    def _forget(self, link: tuple[str, str]) -> None:
        for store in (self._last, self._rate, self._rate_heard, self._burst_s):
            store.pop(link, None)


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
