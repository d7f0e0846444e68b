"""From records to graph additions, shared by the online tracker and the batch smoother.

A node enters the graph when it can be localised: from its first absolute fix, or from a
synthetic aperture of ranges to nodes already known (the location-velocity solver). Until
then its ranges are buffered and its status says why it is waiting. Ranges between known
nodes go straight into the graph, weighed and gated on their innovation against the
prediction. What a system adds (TrackIO's turn detectors and mirror hypotheses, PnPLoc's
overheard exchanges, anchor selection, TDoA-only entry) comes in through its plug-ins.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from factors.registry import MeasurementModel, model_of
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import TYPE_NAMES, Altitude, Anchor, Fix, Range, Record, Tdoa, record_time
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.absolute import Absolute
from fgloc.estimator.chains import MotionModel
from fgloc.estimator.delta import AddResult
from fgloc.estimator.gate import InnovationGate
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.lifecycle import Lifecycle
from fgloc.estimator.pending import PendingNode
from fgloc.estimator.policy import Plugin, PluginFactory, RoundEvents
from fgloc.estimator.selfcheck import Inconsistency, reenter
from fgloc.estimator.stillness import Stillness

MANY_PENDING = 100  # this many nodes waiting to enter is warned about (junk IDs?)


class Frontend:
    """Dispatches records to the graph builder and keeps every node's status."""

    def __init__(
        self,
        config: EstimatorConfig,
        builder: GraphBuilder,
        uncertainty: Callable[[str], float] | None = None,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        """`uncertainty(node)` gives a tracked node's current position sigma (m), so that an
        aperture weighs ranges to well-known nodes more than ranges to uncertain ones;
        `plugins` build the systems' parts in the decisions (`policy.Plugin`)."""
        self.config = config
        self.builder = builder
        self.uncertainty = uncertainty or (lambda node_id: 0.0)
        self.status: dict[str, NodeStatus] = {}
        self.pending: dict[str, PendingNode] = {}
        self.fixed_nodes: set[str] = set()
        self.counts: Counter[str] = Counter()
        self.last_measured: dict[str, float] = {}
        self.tracking_since: dict[str, float] = {}
        self._events = RoundEvents()  # this round's, taken by `advance`
        self._warnings: list[str] = []
        self.altitude_nodes: set[str] = set()  # nodes with a height of their own
        self.motion_scale: dict[str, float] = {}  # node -> its motion noise's multiplier
        self.plugins: list[Plugin] = [make(config, self) for make in plugins]
        self.gate = InnovationGate(
            config, builder, self.uncertainty, self.last_measured, self.counts, self.plugins
        )
        self.lifecycle = Lifecycle(self)
        self.stillness = Stillness(config, builder)
        self.absolute = Absolute(self)

    def initialize_pending(self, now: float, budget: int | None = None) -> list[str]:
        """Pending nodes that can enter do (`Lifecycle.initialize_pending`)."""
        entered = self.lifecycle.initialize_pending(now, budget)
        indoor = lambda n: self._own(n) and n not in self.fixed_nodes  # noqa: E731
        self.stillness.decide(now, indoor, self.counts)
        return entered

    def retire_lost(self, now: float) -> list[str]:
        """Nodes silent too long leave (`Lifecycle.retire_lost`)."""
        return self.lifecycle.retire_lost(now)

    def take_events(self) -> RoundEvents:
        """The round's events so far (see `advance`), and a new round begins."""
        events, self._events = self._events, RoundEvents()
        return events

    def motion_break(self, node_id: str, t0: float, t1: float) -> None:
        """A plug-in found that the node's motion changed between `t0` and `t1`."""
        self._events.breaks.append((node_id, t0, t1))

    @property
    def turn_events(self) -> list[tuple[str, float]]:
        """(node, t) where a plug-in's detected turn began (read by `fgloc.bench.turns`)."""
        return [e for p in self.plugins for e in p.history("turn")]

    @property
    def maneuver_events(self) -> list[tuple[str, float]]:
        """(node, t) of a plug-in's innovation jumps beside its turn test."""
        return [e for p in self.plugins for e in p.history("maneuver")]

    # -- records -----------------------------------------------------------------------------

    def ingest(self, record: Record) -> None:
        t = record_time(record)
        if t is not None:
            for plugin in self.plugins:
                plugin.observe_time(t)
        if isinstance(record, Range):
            self._range(record)
        elif isinstance(record, Fix):
            self.absolute.fix(record)
        elif isinstance(record, Altitude):
            self.absolute.altitude(record)
        elif isinstance(record, Anchor):
            self.absolute.anchor(record)
        elif any(plugin.take(record) for plugin in self.plugins):
            pass
        elif (model := model_of(TYPE_NAMES.get(type(record), ""))) is not None:
            self._measurement(record, model)
        else:
            self.counts[f"unused: {type(record).__name__.lower()} records"] += 1

    def _measurement(self, record: Record, model: MeasurementModel) -> None:
        """A record of a registered type with no policy of its own: into the graph once every
        node it names is (nodes are not entered from it, and it is not gated). Its factor
        carries the robust kernel where it lands on keyframes; between keyframes it goes in
        interpolated, with its plain sigma. It names each node once and at least one that is
        not an anchor (it would constrain nothing), else it is counted unused."""
        t = record_time(record)
        nodes = model.nodes(record)
        if t is None:
            return
        if len(set(nodes)) < len(nodes) or all(n in self.builder.anchors for n in nodes):
            self.counts[f"unused: {model.kind} naming a node twice or only anchors"] += 1
            return
        for node_id in nodes:
            if self._own(node_id):
                self.touch(node_id, t)
        if not all(self.builder.has(n) for n in nodes):
            if isinstance(record, Tdoa) and self._to_anchors_of_pending(nodes):
                self.pending[nodes[0]].tdoas.append((t, record))
                self.counts["buffered: tdoa"] += 1
                return
            self.counts[f"unused: {model.kind} before its nodes are localised"] += 1
            return
        sigma, weight = self.gate.record_sigma(model, record), 1.0
        if isinstance(record, Tdoa):
            if not all(plugin.admits_tdoa(record, t) for plugin in self.plugins):
                return
            gated = self.gate.tdoa_weight(record, sigma)
            if gated is None:
                return
            for plugin in self.plugins:
                sigma = plugin.tdoa_sigma(record, t, sigma)
            weight = gated
        added = self.builder.add_measurement(model, t, nodes, model.measured(record), sigma, weight)
        self.count_added(added, model.kind)
        if added != AddResult.TOO_OLD:
            for node_id in nodes:
                if node_id in self.builder.chains:
                    self.last_measured[node_id] = max(self.last_measured.get(node_id, t), t)

    def _to_anchors_of_pending(self, nodes: tuple[str, ...]) -> bool:
        """A TDoA of a pending tag between two anchors (it can enter from such TDoAs)."""
        tag, *ends = nodes
        return tag in self.pending and all(e in self.builder.anchors for e in ends)

    def warn(self, message: str) -> None:
        """Keep a warning for status.json, once."""
        if message not in self._warnings:
            self._warnings.append(message)

    def warnings(self) -> list[str]:
        """Warnings about the anchors and the log, oldest first."""
        head = [w] if (w := self.absolute.anchor_warning) else []
        quiet = [w for plugin in self.plugins for w in plugin.warnings()]
        return head + self._warnings + quiet + self.lifecycle.many_pending()

    def touch(self, node_id: str, t: float) -> NodeStatus:
        st = self.status.get(node_id)
        if st is None:
            st = self.status[node_id] = NodeStatus(node_id, "pending", "no measurement yet", t)
        st.last_t = t if st.last_t is None else max(st.last_t, t)
        st.measurements += 1
        if st.state == "lost":
            st.state, st.reason = "pending", "re-acquiring after loss"
        if st.state == "pending" and node_id not in self.pending:
            self.pending[node_id] = PendingNode(node_id, t)
        return st

    def _range(self, rec: Range) -> None:
        for node_id in (rec.a, rec.b):
            if self._own(node_id):
                self.touch(node_id, rec.t)
            elif node_id in self.builder.anchors:
                for plugin in self.plugins:
                    plugin.heard_anchor(node_id, rec.t)
        sigma = self.range_sigma(rec)
        known_a, known_b = self.builder.has(rec.a), self.builder.has(rec.b)
        if known_a and known_b:
            self._range_in_graph(rec, sigma)
        elif (known_a or known_b) and self._settled(rec.a if known_a else rec.b, rec.t):
            known, other = (rec.a, rec.b) if known_a else (rec.b, rec.a)
            c = self.builder.predict(known, rec.t)
            sigma_known = self.uncertainty(known)
            sigma_ap = float(np.hypot(sigma, sigma_known))
            self.pending[other].ranges.append((rec.t, known, c, sigma_ap, sigma_known, rec))
            self.counts["buffered: range"] += 1
        elif known_a or known_b:
            self.counts["unused: range to a node that only just entered"] += 1
        else:
            self.counts["unused: range between two nodes not yet localised"] += 1

    def range_sigma(self, rec: Range) -> float:
        """A range's sigma as it goes in: its own (or the default), floored, plus the extra."""
        return self.config.range.sigma_of(rec.sigma)

    def _range_in_graph(self, rec: Range, sigma: float) -> None:
        weight, innovation, sigma_innovation, offset = self.gate.range(rec, sigma)
        if weight is None:
            self._events.gated.append((rec, sigma))
            self._events.outliers.append(
                RangeResidual(
                    rec.t,
                    rec.a,
                    rec.b,
                    rec.range,
                    innovation,
                    sigma,
                    weight=0.0,
                    innovation_m=innovation,
                    innovation_sigma_m=sigma_innovation,
                    flag="outlier",
                )
            )
            return
        added = self.builder.add_range(
            rec.t, rec.a, rec.b, rec.range, sigma, weight, sigma_innovation, innovation, offset
        )
        self.count_added(added, "range")
        self.stillness.keep(rec.t, rec.a, rec.b, rec.range, sigma, self.uncertainty)
        for node_id in (rec.a, rec.b):
            if self._own(node_id):
                self.last_measured[node_id] = max(self.last_measured.get(node_id, rec.t), rec.t)

    def geometry(self, node_id: str, world_p: np.ndarray) -> dict[str, object]:
        """What the plug-ins add to a node's estimate at `world_p` (PnPLoc: its GDOP)."""
        out: dict[str, object] = {}
        for plugin in self.plugins:
            out |= plugin.estimate_extra(node_id, world_p)
        return out

    def _own(self, node_id: str) -> bool:
        """A node this graph estimates: not an anchor, nor another graph's node."""
        return node_id not in self.builder.anchors and node_id not in self.builder.externals

    def _settled(self, node_id: str, t: float) -> bool:
        """An anchor, or a node tracked long enough to serve as the other end of an aperture."""
        if not self._own(node_id):
            return True  # an anchor, or settled in its own graph
        return elapsed_reaches(self.tracking_since.get(node_id, t), t, self.config.init.settle_s)

    def count_added(self, result: AddResult, kind: str) -> None:
        if result == AddResult.TOO_OLD:
            self.counts[f"dropped: {kind} older than the window"] += 1
        elif result == AddResult.DEFERRED:
            self.counts[f"deferred: {kind} (waits for the next keyframe)"] += 1
        else:
            self.counts[f"used: {kind}"] += 1

    # -- node lifecycle ----------------------------------------------------------------------

    def motion_of(self, node_id: str) -> MotionModel:
        model = MotionModel.of_node(self.config.motion, node_id, node_id in self.fixed_nodes)
        return model.scaled(self.motion_scale.get(node_id, 1.0))

    def reenter(self, found: Inconsistency, recent: list[Range]) -> None:
        """The self-check found a node inconsistent (`selfcheck.reenter`)."""
        reenter(self, found, recent, self.uncertainty, self.range_sigma)

    def now_tracking(self, node_id: str, t: float, reason: str) -> None:
        self.pending.pop(node_id, None)
        st = self.status[node_id]
        st.state, st.reason, st.ambiguous = "tracking", reason, False
        st.undetermined, st.undetermined_sigma_m = None, None
        self.last_measured[node_id] = t
        self.tracking_since[node_id] = t

    def replay(self, node: PendingNode, t0: float, measured: list[Range | Tdoa]) -> None:
        """A node that just entered at `t0`: its buffered measurements and its heights since
        go into the graph as ordinary factors, in time order."""
        self.pending.pop(node.node_id, None)
        replay: list[Range | Tdoa | Altitude] = list(measured)
        replay += [Altitude(t, node.node_id, z, sig) for t, z, sig in node.altitudes if t >= t0]
        for record in sorted(replay, key=lambda r: r.t):
            self.ingest(record)

    def report(self) -> list[NodeStatus]:
        return sorted(self.status.values(), key=lambda s: (s.state != "tracking", s.node_id))
