"""The online tracker at scale: the UAV in a graph of its own, the nodes in bounded shards.

Given the UAV's trajectory, a node's estimate depends on its own ranges (TrackIO §3.1); one
joint graph couples every node through the UAV's states instead, so every round puts every
node's newest state into iSAM2's root clique and a round costs more than linearly in nodes.
Here:

- Each node with absolute fixes (a UAV and its GPS), with its ranges to anchors (the ground
  beacons), is an upstream graph of its own.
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

A round costs one small graph per UAV plus one bounded graph per shard: linear in nodes.
The graphs run in `online.workers` processes (`graphpool.py`): the UAVs' graphs first, then
the shards, each phase on every worker at once.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from factors.registry import model_of
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import (
    TYPE_NAMES,
    Altitude,
    Anchor,
    Fix,
    Range,
    Record,
    record_time,
)
from fgloc.core.results import NodeStatus, RoundResult
from fgloc.estimator.chains import ExternalState
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.graphpool import GraphJob, GraphOutput, LocalPool, ProcessPool
from fgloc.estimator.policy import PluginFactory, PolicyFactory


@dataclass
class _Graph:
    upstream: bool
    nodes: set[str] = field(default_factory=set)
    records: list[Record] = field(default_factory=list)  # this round's


class DecoupledTracker:
    """Causal tracking over one graph per UAV and node shards; one main method, `update`.
    `close()` ends the worker processes (a context manager does it too)."""

    def __init__(
        self,
        config: EstimatorConfig,
        policy: PolicyFactory = Frontend,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        # one-node shards with the NLOS mixture: 1.40 -> 3.03 m static (tests/test_decoupled)
        config = config.without_nlos_mixture()
        self.config = config
        workers = config.online.workers
        plugins = tuple(plugins)
        self.plugins = plugins
        self.pool = (
            ProcessPool(config, policy, workers, plugins)
            if workers > 1
            else LocalPool(config, policy, plugins)
        )
        self.graphs: list[_Graph] = []
        self.graph_of: dict[str, int] = {}  # node -> the graph that estimates it
        self.anchor_ids: set[str] = set()
        self._anchor_records: list[Record] = []  # every graph gets them (anchors, regions...)
        self._waiting: dict[str, list[Record]] = {}  # records of nodes not placed yet
        self.states: dict[str, ExternalState] = {}  # every node's newest state, last round
        self._counts: Counter[str] = Counter()
        self.now = -np.inf

    def __enter__(self) -> DecoupledTracker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.pool.close()

    def update(self, records: Sequence[Record]) -> RoundResult:
        """Add one round of records (in arrival order) and return the round's estimates."""
        start = time.perf_counter()
        times = [t for r in records if (t := record_time(r)) is not None]
        if times:
            self.now = max(self.now, max(times))
        for g in self.graphs:
            g.records = []
        for record in records:
            for index, rec in self._destinations(record):
                self.graphs[index].records.append(rec)
        wanted = self._wanted()
        upstream = self._run([self._upstream_job(i, wanted.get(i, [])) for i in self._kind(True)])
        answers = {
            key: state
            for out in upstream
            for key, state in zip(wanted.get(out.index, []), out.answers, strict=True)
        }
        shards = self._run([self._shard_job(i, answers) for i in self._kind(False)])
        outputs = upstream + shards
        self.states = {n: s for out in outputs for n, s in out.states.items()}
        for out in outputs:
            self._release(out.index, out.result.lost)
        results = [out.result for out in outputs]
        return RoundResult(
            self.now,
            [e for r in results for e in r.estimates],
            [res for r in results for res in r.residuals],
            time.perf_counter() - start,
            [n for r in results for n in r.entered],
            [n for r in results for n in r.lost],
            {n: d for r in results for n, d in r.diagnostics.items()},
        )

    def _kind(self, upstream: bool) -> list[int]:
        """The graphs of UAVs (or the shards) with nodes or records this round: a graph
        whose nodes all left is not run."""
        return [
            i
            for i, g in enumerate(self.graphs)
            if g.upstream == upstream and (g.nodes or g.records)
        ]

    def _release(self, index: int, lost: list[str]) -> None:
        """Nodes that left a shard free its slot; heard again, they are placed anew. A UAV
        keeps its graph (it re-enters there from its next fix)."""
        if self.graphs[index].upstream:
            return
        for node_id in lost:
            if self.graph_of.get(node_id) == index:
                del self.graph_of[node_id]
                self.graphs[index].nodes.discard(node_id)

    def _run(self, jobs: list[GraphJob]) -> list[GraphOutput]:
        return self.pool.run(jobs, self.now) if jobs else []

    # -- routing -----------------------------------------------------------------------------

    def _destinations(self, record: Record) -> list[tuple[int, Record]]:
        if isinstance(record, Anchor):
            self._anchor(record)
            return [(i, record) for i in range(len(self.graphs))]
        route = self._route(record)
        if route == ():  # a plug-in's part of the world (a region): every graph gets it
            self._anchor_records.append(record)
            return [(i, record) for i in range(len(self.graphs))]
        if isinstance(record, Fix) and record.id not in self.anchor_ids:
            waited = [] if record.id in self.graph_of else self._new_graph(record.id, True)
            return [*waited, (self.graph_of[record.id], record)]
        if isinstance(record, Fix | Altitude):
            return self._of_one_node(record.id, record)
        nodes = route if route is not None else self._nodes_named(record)
        if nodes is None:  # not a measurement: the first graph counts it
            return self._to_first(record)
        own = [n for n in nodes if n not in self.anchor_ids]
        if len(set(nodes)) < len(nodes) or not own:
            self._counts[
                f"unused: {type(record).__name__.lower()} naming a node twice or only anchors"
            ] += 1
            return []
        return self._of_many(own, nodes, record)

    def _route(self, record: Record) -> tuple[str, ...] | None:
        """Where a plug-in sends a record of its system (`Plugin.routes`), None if none does."""
        for factory in self.plugins:
            routes = getattr(factory, "routes", None)
            found = routes(record) if routes is not None else None
            if found is not None:
                return tuple(found)
        return None

    def _nodes_named(self, record: Record) -> tuple[str, ...] | None:
        if isinstance(record, Range):
            return (record.a, record.b)
        model = model_of(TYPE_NAMES.get(type(record), ""))
        return None if model is None else model.nodes(record)

    def _of_one_node(self, node_id: str, record: Record) -> list[tuple[int, Record]]:
        if node_id in self.graph_of:
            return [(self.graph_of[node_id], record)]
        if node_id in self.anchor_ids:
            return self._to_first(record)  # a fix or height of an anchor: counted there
        waiting = self._waiting.setdefault(node_id, [])
        waiting.append(record)
        if len(waiting) > MAX_WAITING:
            del waiting[0]
            self._counts[f"dropped: {TYPE_NAMES[type(record)]} of a node not placed yet"] += 1
        return []

    def _to_first(self, record: Record) -> list[tuple[int, Record]]:
        """To the first graph, whose frontend counts what it does not use."""
        if self.graphs:
            return [(0, record)]
        self._counts[f"unused: {type(record).__name__.lower()} records before any node"] += 1
        return []

    def _of_many(
        self, own: list[str], nodes: tuple[str, ...], record: Record
    ) -> list[tuple[int, Record]]:
        """A measurement between nodes (or nodes and anchors): to the graph of its least
        certain node (a node heard first here is placed beside the one it ranges)."""
        placed = [n for n in own if n in self.graph_of]
        if not placed and len(own) == len(nodes):
            self._counts["unused: range between two nodes not yet localised"] += 1
            return []
        # a node heard first goes beside a node it ranges (or, ranging anchors only, into the
        # newest shard with room)
        out: list[tuple[int, Record]] = []
        for n in own:
            if n not in self.graph_of:
                out += self._place(n, near=placed)
                placed.append(n)
        in_shards = [n for n in own if not self._upstream(n)]
        target = max(in_shards, key=self._uncertainty) if in_shards else own[0]
        return [*out, (self.graph_of[target], record)]

    def _place(self, node_id: str, near: list[str]) -> list[tuple[int, Record]]:
        """Put a new node in a shard, beside a node it ranges while that shard has room."""
        cap = self.config.online.shard_nodes
        beside = [self.graph_of[n] for n in near if not self._upstream(n)]
        shards = [i for i, g in enumerate(self.graphs) if not g.upstream]
        roomy = [i for i in beside if len(self.graphs[i].nodes) < cap]
        # else the newest shard with room (slots free up as nodes leave)
        roomy = roomy or [i for i in reversed(shards) if len(self.graphs[i].nodes) < cap][:1]
        if not roomy:
            return self._new_graph(node_id, False)
        return self._assign(node_id, roomy[0])

    def _new_graph(self, node_id: str, upstream: bool) -> list[tuple[int, Record]]:
        """A graph for a new UAV or shard, given the anchors so far and the node's records."""
        index = len(self.graphs)
        # stagger the graphs' marginalisation over its grid, so few re-eliminate per round
        every = self.config.online.marginalize_every_s
        self.pool.create(index, (index * GOLDEN * every) % every)
        self.graphs.append(_Graph(upstream))
        return [(index, a) for a in self._anchor_records] + self._assign(node_id, index)

    def _assign(self, node_id: str, index: int) -> list[tuple[int, Record]]:
        self.graph_of[node_id] = index
        self.graphs[index].nodes.add(node_id)
        return [(index, r) for r in self._waiting.pop(node_id, [])]

    def _anchor(self, record: Anchor) -> None:
        """A new anchor; a node tracked until its anchor record arrives becomes it (its graph
        gets the record like every graph, and its frontend turns the node into the anchor)."""
        if record.id not in self.anchor_ids:
            self.anchor_ids.add(record.id)
            self._anchor_records.append(record)
            index = self.graph_of.pop(record.id, None)
            if index is not None:
                self.graphs[index].nodes.discard(record.id)

    def _upstream(self, node_id: str) -> bool:
        index = self.graph_of.get(node_id)
        return index is not None and self.graphs[index].upstream

    def _uncertainty(self, node_id: str) -> float:
        """A node's position variance at its newest state; inf while not tracked."""
        state = self.states.get(node_id)
        return np.inf if state is None else float(np.trace(state.cov_p))

    # -- states of other graphs' nodes -----------------------------------------------------

    def _foreign(self, index: int, record: Record) -> list[str]:
        """The nodes a record names that another graph estimates."""
        nodes = self._nodes_named(record) or ()
        return [
            n
            for n in nodes
            if n in self.graph_of and self.graph_of[n] != index and n not in self.anchor_ids
        ]

    def _wanted(self) -> dict[int, list[tuple[str, float]]]:
        """The UAV states the shards' records need, by UAV graph (solved this round)."""
        wanted: dict[int, list[tuple[str, float]]] = {}
        for i in self._kind(False):
            for record in self.graphs[i].records:
                t = record_time(record)
                for n in self._foreign(i, record):
                    if t is not None and self._upstream(n):
                        wanted.setdefault(self.graph_of[n], []).append((n, t))
        return {i: sorted(set(w)) for i, w in wanted.items()}

    def _upstream_job(self, index: int, wanted: list[tuple[str, float]]) -> GraphJob:
        graph = self.graphs[index]
        job = GraphJob(index, [], wanted=wanted)
        self._give_externals(index, graph.records, job, {})
        return job

    def _shard_job(
        self, index: int, answers: dict[tuple[str, float], ExternalState | None]
    ) -> GraphJob:
        job = GraphJob(index, [])
        named = self._give_externals(index, self.graphs[index].records, job, answers)
        if named:
            # the UAVs' error persists over many rounds (a GPS bias) and moves every node it
            # ranges alike, while each range took it as if new: what the shard reports gets
            # the mean covariance of the UAV states its records named this round
            job.persistent_cov = np.mean([s.cov_p for s in named], axis=0)
        return job

    def _give_externals(
        self,
        index: int,
        records: list[Record],
        job: GraphJob,
        answers: dict[tuple[str, float], ExternalState | None],
    ) -> list[ExternalState]:
        """Fill the job with the records and the states of the other graphs' nodes they name:
        a UAV's solved this round, a node's of the last round (a record whose other end has
        no state yet is counted and dropped). Returns the UAV states given."""
        upstream_states: list[ExternalState] = []
        for record in records:
            t = record_time(record)
            states = [self._state_of(n, t, answers) for n in self._foreign(index, record)]
            if any(s is None for s in states):
                self._counts["dropped: measurement naming another graph's node with no state"] += 1
                continue
            for s in states:
                assert s is not None
                job.externals.append(s)
                if self._upstream(s.node_id):
                    upstream_states.append(s)
            job.records.append(record)
        return upstream_states

    def _state_of(
        self, node_id: str, t: float | None, answers: dict[tuple[str, float], ExternalState | None]
    ) -> ExternalState | None:
        if t is not None and (node_id, t) in answers:
            return answers[(node_id, t)]
        return self.states.get(node_id)

    # -- reports -----------------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Every graph's counts added; of anchors, the largest (every graph sees every anchor
        record, and a count about one anchor is in one graph)."""
        total = Counter(self._counts)
        for report in self.pool.reports().values():
            for key, n in report.counts.items():
                total[key] = max(total[key], n) if "anchor" in key else total[key] + n
        total["graphs: UAV"] = sum(g.upstream for g in self.graphs)
        total["graphs: node shards"] = sum(not g.upstream for g in self.graphs)
        return dict(total)

    def status(self) -> list[NodeStatus]:
        seen: dict[str, NodeStatus] = {}
        for report in self.pool.reports().values():
            for st in report.status:
                # a node that left one graph may be tracked in another now
                if st.node_id not in seen or _rank(st) < _rank(seen[st.node_id]):
                    seen[st.node_id] = st
        return sorted(seen.values(), key=lambda s: (s.state != "tracking", s.node_id))

    def warnings(self) -> list[str]:
        reports = self.pool.reports().values()
        return list(dict.fromkeys(w for r in reports for w in r.warnings))

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return self.pool.anchor_positions(0) if self.graphs else {}


def _rank(status: NodeStatus) -> int:
    return {"tracking": 0, "pending": 1, "lost": 2, "anchor": 3}.get(status.state, 4)


MAX_WAITING = 64  # records kept per node not placed yet (altitudes before its first range)
GOLDEN = 0.6180339887  # spreads the graphs' offsets evenly over the grid, however many
