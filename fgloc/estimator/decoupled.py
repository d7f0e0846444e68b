"""The online tracker at scale: the UAV in a graph of its own, the nodes in bounded shards.

Given the UAV's trajectory, a node's estimate depends on its own ranges (TrackIO §3.1); one
joint graph couples every node through the UAV's states instead, so every round puts every
node's newest state into iSAM2's root clique and a round costs more than linearly in nodes.
Here:

- Nodes with absolute fixes (the UAV and its GPS), with their ranges to anchors (the ground
  beacons), form the upstream graph.
- Every other node belongs to one shard of at most `online.shard_nodes` nodes: the shard of
  the node it is first heard ranging, while that has room, else the newest shard with room.
  A node stays in its shard.
- A range to an upstream node enters a shard as a range to a point whose prior is the
  upstream graph's estimate and covariance at the range's time, solved this round: the UAV's
  uncertainty is considered (its correlation over time is not), and the UAV is not moved by
  the nodes.
- A range between two nodes of one shard is joint, so a hop2 node corrects a turning hop1
  node (TrackIO Fig. 21). One between shards goes to the shard of the less certain end (a
  node not tracked yet is the least certain), the other end considered at its state of the
  previous round; it is used once, so no information goes round in a loop.

A round costs the upstream graph plus one bounded graph per shard: linear in nodes.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence

import numpy as np

from factors.registry import model_of
from fgloc.config import EstimatorConfig
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.graph import ExternalState
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.policy import PolicyFactory
from fgloc.measurements import (
    TYPE_NAMES,
    Altitude,
    Anchor,
    Fix,
    Range,
    Record,
    record_time,
)
from fgloc.results import NodeStatus, RoundResult

UPSTREAM = -1  # the shard index of an upstream node


class DecoupledTracker:
    """Causal tracking over an upstream graph and node shards; one main method, `update`."""

    def __init__(self, config: EstimatorConfig, policy: PolicyFactory = Frontend) -> None:
        self.config = config
        self._policy = policy
        self.upstream = OnlineTracker(config, policy)
        self.shards: list[OnlineTracker] = []
        self.shard_of: dict[str, int] = {}  # node -> shard index, UPSTREAM for upstream nodes
        self.anchor_ids: set[str] = set()
        self._anchor_records: list[Anchor] = []
        self._waiting: dict[str, list[Record]] = {}  # records of nodes not placed yet
        self.states: dict[str, ExternalState] = {}  # every shard node's newest state
        self._counts: Counter[str] = Counter()
        self.now = -np.inf

    def update(self, records: Sequence[Record]) -> RoundResult:
        """Add one round of records (in arrival order) and return the round's estimates."""
        start = time.perf_counter()
        times = [t for r in records if (t := record_time(r)) is not None]
        if times:
            self.now = max(self.now, max(times))
        upstream_records, by_shard = self._route(records)
        results = [self.upstream.update(upstream_records)]
        for i, shard in enumerate(self.shards):
            results.append(shard.update(self._with_externals(i, by_shard.get(i, []))))
        self.states = {n: s for shard in self.shards for n, s in shard.states().items()}
        return RoundResult(
            self.now,
            [e for r in results for e in r.estimates],
            [res for r in results for res in r.residuals],
            time.perf_counter() - start,
            [n for r in results for n in r.entered],
            [n for r in results for n in r.lost],
        )

    # -- routing -----------------------------------------------------------------------------

    def _route(self, records: Sequence[Record]) -> tuple[list[Record], dict[int, list[Record]]]:
        """Each record to the graph that estimates the nodes it names."""
        upstream: list[Record] = []
        by_shard: dict[int, list[Record]] = {}
        for record in records:
            for dest, rec in self._destinations(record):
                (upstream if dest == UPSTREAM else by_shard.setdefault(dest, [])).append(rec)
        return upstream, by_shard

    def _destinations(self, record: Record) -> list[tuple[int, Record]]:
        if isinstance(record, Anchor):
            self._anchor(record)
            return [(i, record) for i in (UPSTREAM, *range(len(self.shards)))]
        if isinstance(record, Fix):
            waited = [] if record.id in self.shard_of else self._assign(record.id, UPSTREAM)
            return [*waited, (self.shard_of[record.id], record)]
        if isinstance(record, Altitude):
            return self._of_one_node(record.id, record)
        nodes = self._nodes_named(record)
        if nodes is None:
            return [(UPSTREAM, record)]  # not a measurement: the upstream frontend counts it
        own = [n for n in nodes if n not in self.anchor_ids]
        if len(set(nodes)) < len(nodes) or not own:
            return [(UPSTREAM, record)]  # names a node twice, or only anchors: counted there
        return self._of_many(own, record)

    def _nodes_named(self, record: Record) -> tuple[str, ...] | None:
        if isinstance(record, Range):
            return (record.a, record.b)
        model = model_of(TYPE_NAMES.get(type(record), ""))
        return None if model is None else model.nodes(record)

    def _of_one_node(self, node_id: str, record: Record) -> list[tuple[int, Record]]:
        if node_id in self.shard_of:
            return [(self.shard_of[node_id], record)]
        if node_id in self.anchor_ids:
            return [(UPSTREAM, record)]
        self._waiting.setdefault(node_id, []).append(record)
        del self._waiting[node_id][:-MAX_WAITING]
        return []

    def _of_many(self, own: list[str], record: Record) -> list[tuple[int, Record]]:
        """A measurement between nodes: the UAV's beacon ranges upstream, the rest to the
        shard of its least certain node (placing a new node beside the one it ranges)."""
        placed = [n for n in own if n in self.shard_of]
        if not placed:
            self._counts["unused: range between two nodes not yet localised"] += 1
            return []
        if all(self._upstream(n) for n in own):
            return [(UPSTREAM, record)]
        out: list[tuple[int, Record]] = []
        for n in own:
            if n not in self.shard_of:
                out += self._place(n, near=placed)
        shard_nodes = [n for n in own if self.shard_of[n] != UPSTREAM]
        target = max(shard_nodes, key=self._uncertainty)
        return [*out, (self.shard_of[target], record)]

    def _place(self, node_id: str, near: list[str]) -> list[tuple[int, Record]]:
        """Put a new node in a shard, and hand that shard what the node waited with."""
        cap = self.config.online.shard_nodes
        sizes = Counter(i for i in self.shard_of.values() if i != UPSTREAM)
        beside = [self.shard_of[n] for n in near if self.shard_of[n] != UPSTREAM]
        roomy = [i for i in beside if sizes[i] < cap]
        if roomy:
            return self._assign(node_id, roomy[0])
        if self.shards and sizes[len(self.shards) - 1] < cap:
            return self._assign(node_id, len(self.shards) - 1)
        anchors: list[tuple[int, Record]] = [(len(self.shards), a) for a in self._anchor_records]
        self._new_shard()
        return anchors + self._assign(node_id, len(self.shards) - 1)

    def _assign(self, node_id: str, index: int) -> list[tuple[int, Record]]:
        """Place a node; what it waited with goes to its graph."""
        self.shard_of[node_id] = index
        return [(index, r) for r in self._waiting.pop(node_id, [])]

    def _new_shard(self) -> None:
        shard = OnlineTracker(self.config, self._policy)
        # stagger the shards' marginalisation over the grid, so few re-eliminate per round
        every = self.config.online.marginalize_every_s
        shard.backend.grid_offset_s = (len(self.shards) * GOLDEN * every) % every
        self.shards.append(shard)

    def _anchor(self, record: Anchor) -> None:
        if record.id not in self.anchor_ids:
            self.anchor_ids.add(record.id)
            self._anchor_records.append(record)

    def _uncertainty(self, node_id: str) -> float:
        """A shard node's position variance at its newest state; inf while not tracked."""
        state = self.states.get(node_id)
        return np.inf if state is None else float(np.trace(state.cov_p))

    # -- states of other graphs' nodes -----------------------------------------------------

    def _with_externals(self, index: int, records: list[Record]) -> list[Record]:
        """The records, after giving the shard the states of the other graphs' nodes they
        name (a record whose other end has no state yet is counted and dropped)."""
        shard = self.shards[index]
        kept = []
        for record in records:
            nodes = self._nodes_named(record) or ()
            t = record_time(record)
            others = [n for n in nodes if n in self.shard_of and self.shard_of[n] != index]
            states = [(n, self._state_of(n, t)) for n in others] if t is not None else []
            if any(s is None for _, s in states):
                self._counts["dropped: measurement naming another graph's node with no state"] += 1
                continue
            for n, s in states:
                assert s is not None
                shard.builder.externals.put(n, s)
            kept.append(record)
        shard.builder.externals.prune(self.now)
        self._set_persistent(shard, records)
        return kept

    def _set_persistent(self, shard: OnlineTracker, records: list[Record]) -> None:
        """The upstream error the shard's nodes inherit and its graph does not model: each
        range took the UAV's covariance as if its error were new, but a UAV's error persists
        over many rounds (its GPS bias) and moves every node it ranges alike. So the mean
        covariance of the upstream nodes the shard ranged this round is added to what the
        shard reports (kept from the last round that named one)."""
        named = {n for r in records for n in self._nodes_named(r) or () if self._upstream(n)}
        states = [s for n in sorted(named) if (s := self.upstream.state_at(n, self.now))]
        if states:
            shard.persistent_cov = np.mean([s.cov_p for s in states], axis=0)

    def _upstream(self, node_id: str) -> bool:
        return self.shard_of.get(node_id) == UPSTREAM

    def _state_of(self, node_id: str, t: float) -> ExternalState | None:
        if self._upstream(node_id):
            return self.upstream.state_at(node_id, t)
        return self.states.get(node_id)

    # -- reports -----------------------------------------------------------------------------

    def _graphs(self) -> list[OnlineTracker]:
        return [self.upstream, *self.shards]

    def counts(self) -> dict[str, int]:
        """Every graph's counts added (anchor-record counts once: every graph sees them)."""
        total = Counter(self._counts)
        for i, graph in enumerate(self._graphs()):
            for key, n in graph.counts().items():
                if i == 0 or "anchor" not in key:
                    total[key] += n
        total["shards"] = len(self.shards)
        return dict(total)

    def status(self) -> list[NodeStatus]:
        seen: dict[str, NodeStatus] = {}
        for graph in self._graphs():
            for st in graph.status():
                if st.node_id not in seen or seen[st.node_id].state == "anchor":
                    seen[st.node_id] = st
        return sorted(seen.values(), key=lambda s: (s.state != "tracking", s.node_id))

    def warnings(self) -> list[str]:
        return list(dict.fromkeys(w for g in self._graphs() for w in g.warnings()))

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return self.upstream.anchor_positions()


MAX_WAITING = 64  # records kept per node not placed yet (altitudes before its first range)
GOLDEN = 0.6180339887  # spreads shard offsets evenly over the grid, however many shards
