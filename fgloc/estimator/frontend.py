"""From records to graph additions, shared by the online tracker and the batch smoother.

A node enters the graph when it can be localised: from its first absolute fix, or from a
synthetic aperture of ranges to nodes already known (the location-velocity solver). Until
then its ranges are buffered and its status says why it is waiting. Ranges between known
nodes go straight into the graph; their innovation against the prediction drives TrackIO's
turn detection (§3.1.2), which here raises the node's motion noise for a while instead of
cutting the aperture.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

import numpy as np

from factors import huber_weight
from factors.registry import MODELS, MeasurementModel, model_of
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import (
    TYPE_NAMES,
    Altitude,
    Anchor,
    Fix,
    Range,
    Record,
    Region,
    Tdoa,
    TwrOverheard,
    record_time,
)
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.geometry import anchor_geometry, canonical, fmt_vec
from fgloc.estimator.graph import AddResult, GraphBuilder, MotionModel
from fgloc.estimator.initialize import Aperture, LvSolution, solve_lv
from fgloc.systems.pnploc.entry import solve_tdoa_position
from fgloc.systems.pnploc.gdop import gdop
from fgloc.systems.pnploc.overheard import Rejected, tdoa_from_overheard
from fgloc.systems.pnploc.selection import AnchorSelection
from fgloc.systems.pnploc.sharing import ArrivalSharing
from fgloc.systems.trackio.mirror import MirrorResolver
from fgloc.systems.trackio.silence import Silence
from fgloc.systems.trackio.turns import Turn, TurnDetector, TurnTestConfig

MAX_INDOOR_SPEED_MPS = 3.5
MIN_APERTURE_RANGES = 4  # the fewest with a residual degree of freedom for a 3-D point
MANY_PENDING = 100  # this many nodes waiting to enter is warned about (junk IDs?)
PUT_OFF = "entry attempts put off (init.solves_per_round)"
# a smoother (no budget) solves at most this many entries a round once more nodes wait than
# one a round would reach: thousands of junk IDs worth a solve each cost bounded time
OVERLOADED_SOLVES = 1
Row = TypeVar("Row")
ENTRY_WINDOW_S = 2.0  # a TDoA-only entry fits its newest this long (a velocity needs 1 s)
ENTRY_MAX_TDOAS = 240  # of them, evenly thinned to at most this many
VERTICAL_COS = 0.9  # a weakest direction within 26 degrees of vertical is a height
PREDICTION_SIGMA_M = 0.3  # least uncertainty of a predicted position, for robust weights
GATE_CHI2_1DOF = 23.9  # chi-square, 1 dof, p = 1e-6: a range this unlikely is not the node's


@dataclass
class PendingNode:
    node_id: str
    first_t: float
    # (t, other node, other end position when heard, sigma for the aperture, the other
    # end's own position sigma, the record)
    ranges: deque[tuple[float, str, np.ndarray, float, float, Range]] = field(default_factory=deque)
    altitudes: deque[tuple[float, float, float | None]] = field(default_factory=deque)
    tdoas: deque[tuple[float, Tdoa]] = field(default_factory=deque)  # between anchors
    last_attempt_t: float = -np.inf
    solved: bool = False  # the last attempt ran the solver (it costs time)


class Frontend:
    """Dispatches records to the graph builder and keeps every node's status."""

    def __init__(
        self,
        config: EstimatorConfig,
        builder: GraphBuilder,
        uncertainty: Callable[[str], float] | None = None,
    ) -> None:
        """`uncertainty(node)` gives a tracked node's current position sigma (m), so that an
        aperture weighs ranges to well-known nodes more than ranges to uncertain ones."""
        self.config = config
        self.builder = builder
        self.uncertainty = uncertainty or (lambda node_id: 0.0)
        self.status: dict[str, NodeStatus] = {}
        self.pending: dict[str, PendingNode] = {}
        self.fixed_nodes: set[str] = set()
        self.counts: Counter[str] = Counter()
        self.turn_events: list[tuple[str, float]] = []  # (node, t) where a detected turn began
        self.maneuver_events: list[tuple[str, float]] = []  # innovation jumps beside the test
        # (node, from, to): the span of a detected turn's break, not yet acted on
        self.turn_breaks: list[tuple[str, float, float]] = []
        self.innovation: dict[str, tuple[float, float]] = {}  # (mean, mean square change)
        motion = config.motion
        self.innovation_correlation = ResidualCorrelation(config.range.kernel_k)
        self.turns = TurnDetector(
            TurnTestConfig(window_s=motion.turn_window_s, p_false=motion.turn_p_false)
        )
        self.last_measured: dict[str, float] = {}
        self.tracking_since: dict[str, float] = {}
        self.anchor_warning: str | None = None
        # ranges the gate dropped, kept (when a list) for a smoother to judge again at the end
        self.gated: list[tuple[Range, float]] | None = None
        # this round's ranges that failed the innovation test, for the viewer (taken by the
        # tracker each round)
        self.round_outliers: list[RangeResidual] = []
        self._warnings: list[str] = []
        self.sharing = ArrivalSharing(config.tdoa.coherence_s)
        tdoa = config.tdoa
        self.selection = (
            AnchorSelection(tdoa.max_anchors, tdoa.coherence_s) if tdoa.max_anchors else None
        )
        self.altitude_nodes: set[str] = set()  # nodes with a height of their own
        # a UAV whose fixes stop, an anchor nobody ranges any more: reported, not fatal
        self.fix_silence = Silence("fix", config.online.silence_s)
        self.anchor_silence = Silence("range to anchor", config.online.silence_s)
        self.mirror = MirrorResolver()  # regions, and the mirror hypotheses at entry

    # -- records -----------------------------------------------------------------------------

    def ingest(self, record: Record) -> None:
        t = record_time(record)
        if t is not None:
            self.fix_silence.seen(t)
            self.anchor_silence.seen(t)
        if isinstance(record, Range):
            self._range(record)
        elif isinstance(record, Fix):
            self._fix(record)
        elif isinstance(record, Altitude):
            self._altitude(record)
        elif isinstance(record, Anchor):
            self._anchor(record)
        elif isinstance(record, TwrOverheard):
            self._overheard(record)
        elif isinstance(record, Region):
            self.mirror.add_region(record)
            self.counts["used: region"] += 1
        elif (model := model_of(TYPE_NAMES.get(type(record), ""))) is not None:
            self._measurement(record, model)
        else:
            self.counts[f"unused: {type(record).__name__.lower()} records"] += 1

    def _overheard(self, rec: TwrOverheard) -> None:
        """An exchange between anchors a tag overheard: its TDoA (PnPLoc eq. 3, rho_AB from
        the anchors' positions where known) goes on as a `tdoa` record; an impossible one is
        counted by its fault."""
        out = tdoa_from_overheard(rec, self.builder.anchor_positions())
        if isinstance(out, Rejected):
            self.counts[f"unused: twr_overheard with {out.kind}"] += 1
            return
        self.counts["converted: twr_overheard to tdoa"] += 1
        self.ingest(out)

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
                self._touch(node_id, t)
        if not all(self.builder.has(n) for n in nodes):
            if isinstance(record, Tdoa) and self._to_anchors_of_pending(nodes):
                self.pending[nodes[0]].tdoas.append((t, record))
                self.counts["buffered: tdoa"] += 1
                return
            self.counts[f"unused: {model.kind} before its nodes are localised"] += 1
            return
        sigma, weight = self._sigma(model, record), 1.0
        if isinstance(record, Tdoa):
            if not self._selected(record, t):
                return
            gated = self._tdoa_weight(record, sigma)
            if gated is None:
                return
            # its errors are shared with the tag's other TDoAs
            sigma *= float(np.sqrt(self.sharing.variance_factor(record.tag, record.a, record.b, t)))
            weight = gated
        added = self.builder.add_measurement(model, t, nodes, model.measured(record), sigma, weight)
        self._count(added, model.kind)
        if added != AddResult.TOO_OLD:
            for node_id in nodes:
                if node_id in self.builder.chains:
                    self.last_measured[node_id] = max(self.last_measured.get(node_id, t), t)

    def _to_anchors_of_pending(self, nodes: tuple[str, ...]) -> bool:
        """A TDoA of a pending tag between two anchors (it can enter from such TDoAs)."""
        tag, *ends = nodes
        return tag in self.pending and all(e in self.builder.anchors for e in ends)

    def _anchor(self, rec: Anchor) -> None:
        """A surveyed anchor. The first definition of an ID wins: a later one elsewhere is
        counted and warned about; a node tracked until its anchor record arrives becomes it."""
        world_p = np.asarray(rec.xyz, float)
        if rec.id in self.builder.anchors:
            self._anchor_again(rec.id, world_p, rec.sigma)
            return
        if rec.id in self.builder.chains or rec.id in self.pending:
            self.builder.drop_chain(rec.id)
            self.pending.pop(rec.id, None)
            self.counts["nodes that became anchors mid-log"] += 1
            self.warn(f"'{rec.id}' was tracked as a node until its anchor record arrived")
        self.builder.add_anchor(rec.id, world_p, rec.sigma)
        self.status[rec.id] = NodeStatus(rec.id, "anchor")
        geometry = anchor_geometry(self.builder.anchor_positions(), self.config.range.sigma_m)
        self.anchor_warning = geometry.warning()

    def _anchor_again(self, node_id: str, world_p: np.ndarray, sigma: float | None) -> None:
        moved = float(np.linalg.norm(world_p - self.builder.anchors[node_id][1]))
        tolerance = 3.0 * max(sigma or 0.0, self.config.anchor.exact_sigma_m)
        if moved <= tolerance:
            self.counts["anchor records repeated"] += 1
            return
        self.counts["anchor records conflicting (first definition kept)"] += 1
        self.warn(
            f"anchor '{node_id}' redefined {moved:.2f} m from its first position; "
            "the first definition is kept"
        )

    def warn(self, message: str) -> None:
        """Keep a warning for status.json, once."""
        if message not in self._warnings:
            self._warnings.append(message)

    def warnings(self) -> list[str]:
        """Warnings about the anchors and the log, oldest first."""
        head = [self.anchor_warning] if self.anchor_warning else []
        quiet = self.fix_silence.messages() + self.anchor_silence.messages()
        return head + self._warnings + quiet + self._many_pending()

    def _many_pending(self) -> list[str]:
        if len(self.pending) < MANY_PENDING:
            return []
        put_off = self.counts[PUT_OFF]
        return [
            f"{len(self.pending):,} nodes pending: heard, not localisable yet (unknown or "
            f"corrupt IDs?); {put_off:,} entry attempts put off by the per-round budget, the "
            "best-determined nodes tried first"
        ]

    def _not_for_anchor(self, node_id: str, kind: str) -> bool:
        """Anchors are surveyed: a fix or height of one is counted and not used."""
        if node_id not in self.builder.anchors:
            return False
        self.counts[f"unused: {kind} of an anchor"] += 1
        return True

    def _touch(self, node_id: str, t: float) -> NodeStatus:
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

    def _fix(self, rec: Fix) -> None:
        if self._not_for_anchor(rec.id, "fix"):
            return
        self._touch(rec.id, rec.t)
        self.fixed_nodes.add(rec.id)
        self.fix_silence.heard(rec.id, rec.t)
        sigma = np.broadcast_to(np.asarray(rec.sigma, float), (3,))
        z = np.asarray(rec.xyz, float)
        if rec.id in self.builder.chains:
            self._count(self.builder.add_fix(rec.t, rec.id, z, sigma), "fix")
            self.last_measured[rec.id] = rec.t
            return
        cov = np.diag(sigma**2)
        vel_sigma = self.config.init.vel_sigma_mps
        self.builder.start_chain(
            rec.id, rec.t, z, np.zeros(3), cov, vel_sigma, self._motion(rec.id)
        )
        self._now_tracking(rec.id, rec.t, "entered from its absolute fix")
        self.counts["used: fix"] += 1

    def _altitude(self, rec: Altitude) -> None:
        if self._not_for_anchor(rec.id, "altitude"):
            return
        self._touch(rec.id, rec.t)
        self.altitude_nodes.add(rec.id)
        sigma = rec.sigma or self.config.altitude.sigma_m
        if rec.id in self.builder.chains:
            self._count(self.builder.add_altitude(rec.t, rec.id, rec.z, sigma), "altitude")
            return
        self.pending[rec.id].altitudes.append((rec.t, rec.z, rec.sigma))
        self.counts["buffered: altitude"] += 1

    def _range(self, rec: Range) -> None:
        for node_id in (rec.a, rec.b):
            if self._own(node_id):
                self._touch(node_id, rec.t)
            elif node_id in self.builder.anchors:
                self.anchor_silence.heard(node_id, rec.t)
        cfg = self.config.range
        sigma = float(np.hypot(max(rec.sigma or cfg.sigma_m, cfg.sigma_floor_m), cfg.extra_sigma_m))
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

    def _range_in_graph(self, rec: Range, sigma: float) -> None:
        world_p = {n: self.builder.predict(n, rec.t) for n in (rec.a, rec.b)}
        var_h = {n: self._prediction_var(n, rec.t) for n in (rec.a, rec.b)}
        innovation = rec.range - float(np.linalg.norm(world_p[rec.a] - world_p[rec.b]))
        sigma_innovation = float(np.sqrt(sigma**2 + var_h[rec.a] + var_h[rec.b]))
        weight = self._innovation_weight(
            "range", innovation, sigma, sigma_innovation, rec.t, (rec.a, rec.b)
        )
        if self.config.motion.turn_detector == "glr":
            self.innovation_correlation.observe(rec.a, rec.b, innovation, sigma_innovation)
            self._turn_samples(rec, sigma, world_p, var_h)
        if weight is None:
            if self.gated is not None:
                self.gated.append((rec, sigma))
            self.round_outliers.append(
                RangeResidual(
                    rec.t,
                    rec.a,
                    rec.b,
                    rec.range,
                    innovation,
                    sigma,
                    0.0,
                    innovation,
                    sigma_innovation,
                    "outlier",
                )
            )
            return
        added = self.builder.add_range(
            rec.t, rec.a, rec.b, rec.range, sigma, weight, sigma_innovation, innovation
        )
        self._count(added, "range")
        for node_id in (rec.a, rec.b):
            if self._own(node_id):
                self.last_measured[node_id] = max(self.last_measured.get(node_id, rec.t), rec.t)

    def _selected(self, rec: Tdoa, t: float) -> bool:
        """Anchor selection (`TdoaConfig`): heard strongly enough, and among the tag's
        best-GDOP anchors; what is dropped is counted."""
        cfg = self.config.tdoa
        if cfg.min_rx_dbm is not None and rec.rx_dbm is not None and rec.rx_dbm < cfg.min_rx_dbm:
            self.counts["dropped: tdoa heard below tdoa.min_rx_dbm"] += 1
            return False
        if self.selection is None or rec.tag not in self.builder.chains:
            return True
        anchors = self.builder.anchor_positions()
        if rec.a not in anchors or rec.b not in anchors:
            return True
        here = self.builder.predict(rec.tag, t)
        height_known = rec.tag in self.altitude_nodes
        if not self.selection.admits(rec.tag, rec.a, rec.b, t, here, anchors, height_known):
            self.counts["dropped: tdoa outside the tag's best-GDOP anchors"] += 1
            return False
        return True

    def geometry(self, tag: str, world_p_tag: np.ndarray) -> dict[str, object]:
        """The anchors of a tag's TDoAs in its last `tdoa.coherence_s` and their GDOP at
        `world_p_tag` (flagged beyond `tdoa.max_gdop`), for its estimate; {} for a node
        without TDoAs."""
        anchors = self.builder.anchor_positions()
        pairs = [(a, b) for a, b in self.sharing.pairs(tag) if a in anchors and b in anchors]
        if not pairs:
            return {}
        value = gdop(
            world_p_tag,
            np.array([anchors[a] for a, _ in pairs]),
            np.array([anchors[b] for _, b in pairs]),
            tag in self.altitude_nodes,
        )
        out: dict[str, object] = {
            "anchors": sorted({n for pair in pairs for n in pair}),
            "gdop": round(value, 2) if np.isfinite(value) else None,
        }
        max_gdop = self.config.tdoa.max_gdop
        if max_gdop is not None and not value <= max_gdop:
            out["poor_geometry"] = True
            self.counts["estimates flagged: poor geometry (GDOP over tdoa.max_gdop)"] += 1
        return out

    def _tdoa_weight(self, rec: Tdoa, sigma: float) -> float | None:
        """A TDoA's Huber weight from its innovation against its ends' predicted positions
        (the gradient carries their uncertainty into the TDoA), as a range's; None, and
        counted, when it fails the innovation chi-square test (a misdetected first path)."""
        p_tag, p_a, p_b = (self.builder.predict(n, rec.t) for n in (rec.tag, rec.a, rec.b))
        to_a, to_b = p_a - p_tag, p_b - p_tag
        dist_a, dist_b = (
            max(float(np.linalg.norm(to_a)), 1e-6),
            max(float(np.linalg.norm(to_b)), 1e-6),
        )
        innovation = rec.tdoa - (dist_b - dist_a)
        grad_tag, grad_a, grad_b = to_a / dist_a - to_b / dist_b, to_a / dist_a, to_b / dist_b
        sigma_innovation = float(
            np.sqrt(
                sigma**2
                + float(grad_tag[:2] @ grad_tag[:2]) * self._prediction_var(rec.tag, rec.t)
                + float(grad_a[:2] @ grad_a[:2]) * self._prediction_var(rec.a, rec.t)
                + float(grad_b[:2] @ grad_b[:2]) * self._prediction_var(rec.b, rec.t)
            )
        )
        return self._innovation_weight(
            "tdoa", innovation, sigma, sigma_innovation, rec.t, (rec.tag,)
        )

    def _innovation_weight(
        self,
        kind: str,
        innovation: float,
        sigma: float,
        sigma_innovation: float,
        t: float,
        movers: tuple[str, ...],
    ) -> float | None:
        """A measurement's Huber weight on its innovation, or None (counted) when it fails
        the innovation chi-square test; what the innovation says of a turn goes to the
        tracked `movers`."""
        if innovation**2 > GATE_CHI2_1DOF * sigma_innovation**2:
            self.counts[f"dropped: {kind} failing the innovation chi-square test"] += 1
            return None
        # what the prediction's own uncertainty explains is not evidence of a turn
        steady = float(np.hypot(sigma, PREDICTION_SIGMA_M))
        turn_evidence = innovation * min(1.0, steady / sigma_innovation)
        # with the likelihood-ratio test of turns, this one stays: it catches what a test
        # of one velocity change does not (a state gone stale over a gap, re-entry, TDoA)
        if self.config.motion.turn_detector != "off":
            for node_id in movers:
                if node_id in self.builder.chains:
                    self._maneuver(node_id, t, turn_evidence)
        return huber_weight(innovation, sigma_innovation, self.config.range.kernel_k)

    def _own(self, node_id: str) -> bool:
        """A node this graph estimates: not an anchor, nor another graph's node."""
        return node_id not in self.builder.anchors and node_id not in self.builder.externals

    def _prediction_var(self, node_id: str, t: float) -> float:
        """Variance (m^2, per horizontal axis) of a node's predicted position at `t`: its last
        marginal plus the motion noise since it was last measured (white-noise acceleration:
        q dt^3 / 3 on position, and the velocity's own growth q dt carried over dt)."""
        if node_id in self.builder.anchors:
            return 0.0
        if node_id not in self.builder.chains:
            return max(self.builder.externals.var_h(node_id, t), PREDICTION_SIGMA_M**2)
        sigma_h = self.uncertainty(node_id)
        base = max(0.5 * sigma_h**2, PREDICTION_SIGMA_M**2)
        dt = max(t - self.last_measured.get(node_id, t), 0.0)
        chain = self.builder.chains[node_id]
        q_xy = float(chain.motion.q(float(np.linalg.norm(chain.newest.v[:2])), False)[0])
        return base + q_xy * dt**3 / 3.0 + q_xy * dt * dt**2

    def _settled(self, node_id: str, t: float) -> bool:
        """An anchor, or a node tracked long enough to serve as the other end of an aperture."""
        if not self._own(node_id):
            return True  # an anchor, or settled in its own graph
        return elapsed_reaches(self.tracking_since.get(node_id, t), t, self.config.init.settle_s)

    def _count(self, result: AddResult, kind: str) -> None:
        if result == AddResult.TOO_OLD:
            self.counts[f"dropped: {kind} older than the window"] += 1
        elif result == AddResult.DEFERRED:
            self.counts[f"deferred: {kind} (waits for the next keyframe)"] += 1
        else:
            self.counts[f"used: {kind}"] += 1

    # -- turn detection ----------------------------------------------------------------------

    def _turn_samples(
        self,
        rec: Range,
        sigma: float,
        predicted: dict[str, np.ndarray],
        var_h: dict[str, float],
    ) -> None:
        """Each moving end's range to the other end's prediction (`predicted`, its variance
        `var_h`: the innovation's), for the turn test; a node whose test is due is tested
        (`fgloc.systems.trackio.turns`)."""
        for node_id, other in ((rec.a, rec.b), (rec.b, rec.a)):
            if node_id not in self.builder.chains or node_id in self.fixed_nodes:
                continue
            sigma_pair = float(np.hypot(sigma, np.sqrt(var_h[other])))
            self.turns.add(node_id, rec.t, predicted[other], rec.range, sigma_pair)
            # a node that just entered is still converging: its first window is no test
            since = self.tracking_since.get(node_id, rec.t)
            settled = elapsed_reaches(since, rec.t, self.turns.config.window_s)
            if settled and self.turns.due(node_id, rec.t):
                world_p, world_v = self.builder.chains[node_id].predict(rec.t)
                factor = self.innovation_correlation.variance_factor(node_id)
                turn = self.turns.test(node_id, rec.t, world_p, world_v, factor)
                if turn is not None and not _walkable(turn):
                    # a leg faster than anyone walks: the ranges disagree for another reason
                    # (a stale state after a gap, another node's error), not a turn
                    self.counts["turn tests set aside: a leg faster than walking"] += 1
                elif turn is not None:
                    self._turned(node_id, turn.t_s)
                    half = self.turns.config.break_step_s
                    self.turn_breaks.append((node_id, turn.break_t_s - half, turn.break_t_s + half))

    def _turned(self, node_id: str, t: float, by_innovation: bool = False) -> None:
        """A detected turn (or, beside the likelihood-ratio test, a jump of the range
        innovations: a stale state, kept apart in `maneuver_events`): the node's motion noise
        is raised for `turn_hold_s`."""
        chain = self.builder.chains[node_id]
        if t > chain.turn_until:
            if by_innovation and self.config.motion.turn_detector == "glr":
                self.counts["innovation jumps (motion noise raised)"] += 1
                self.maneuver_events.append((node_id, t))
            else:
                self.counts["turns detected"] += 1
                self.turn_events.append((node_id, t))
        chain.turn_until = t + self.config.motion.turn_hold_s

    def _maneuver(self, node_id: str, t: float, innovation_m: float) -> None:
        """Turn detection: the innovation's departure from its slowly varying mean (the link's
        NLOS bias), smoothed; above the threshold the node's motion noise is raised."""
        if node_id in self.fixed_nodes:
            return
        cfg = self.config.motion
        mean, change = self.innovation.get(node_id, (innovation_m, 0.0))
        d = min(abs(innovation_m - mean), 5.0)
        change = cfg.turn_alpha * d * d + (1 - cfg.turn_alpha) * change
        mean = cfg.bias_alpha * innovation_m + (1 - cfg.bias_alpha) * mean
        self.innovation[node_id] = (mean, change)
        if change > cfg.turn_threshold_m**2:
            self._turned(node_id, t, by_innovation=True)

    # -- node lifecycle ----------------------------------------------------------------------

    def _motion(self, node_id: str) -> MotionModel:
        return MotionModel.of_node(self.config.motion, node_id, node_id in self.fixed_nodes)

    def _now_tracking(self, node_id: str, t: float, reason: str) -> None:
        self.pending.pop(node_id, None)
        st = self.status[node_id]
        st.state, st.reason, st.ambiguous = "tracking", reason, False
        st.undetermined, st.undetermined_sigma_m = None, None
        self.last_measured[node_id] = t
        self.tracking_since[node_id] = t

    def initialize_pending(self, now: float, budget: int | None = None) -> list[str]:
        """Try to bring pending nodes into the graph, at most `budget` solves per call
        (bounded time per round); returns the IDs that entered. The longest-waiting go
        first, in turn, while that reaches every node waiting with an aperture within
        `init.aperture_s`; when more wait than that (many unknown IDs: a corrupt or hostile
        log), the best-determined go first (the most ranges, then the most other ends),
        so real nodes enter while junk IDs wait (and a smoother, with no budget, solves at
        most `OVERLOADED_SOLVES` a round). Solves put off are counted."""
        entered = []
        queue = sorted(self.pending.values(), key=lambda n: n.last_attempt_t)
        if self._contenders(queue, now) > self._capacity(budget or 1):
            queue.sort(key=_entry_priority)
            self.counts["entry rounds with more nodes waiting than the budget reaches"] += 1
            budget = OVERLOADED_SOLVES if budget is None else budget
        attempts = 0
        for i, node in enumerate(queue):
            if budget is not None and attempts >= budget:
                if put_off := self._contenders(queue[i:], now):
                    self.counts[PUT_OFF] += put_off
                break
            before = node.last_attempt_t
            if self._try_enter(node, now):
                entered.append(node.node_id)
            attempts += int(node.last_attempt_t != before and node.solved)
        return entered

    def _contenders(self, nodes: list[PendingNode], now: float) -> int:
        """How many of `nodes` are due for a try and hold enough to solve (an upper bound:
        their oldest ranges may be about to expire)."""
        retry_s = self.config.init.retry_s
        return sum(
            1
            for n in nodes
            if (len(n.ranges) >= MIN_APERTURE_RANGES or n.tdoas)
            and elapsed_reaches(n.last_attempt_t, now, retry_s)
        )

    def _capacity(self, budget: int) -> int:
        """How many waiting nodes `budget` solves a round try, in turn, within an aperture."""
        rounds = self.config.init.aperture_s / self.config.online.round_period_s
        return budget * max(1, int(rounds))

    def _try_enter(self, node: PendingNode, now: float) -> bool:
        cfg = self.config.init
        while node.ranges and elapsed_exceeds(node.ranges[0][0], now, cfg.aperture_s):
            node.ranges.popleft()
        while node.altitudes and elapsed_exceeds(node.altitudes[0][0], now, 4 * cfg.aperture_s):
            node.altitudes.popleft()
        while node.tdoas and elapsed_exceeds(node.tdoas[0][0], now, cfg.aperture_s):
            node.tdoas.popleft()
        if not elapsed_reaches(node.last_attempt_t, now, cfg.retry_s):
            return False
        node.last_attempt_t = now
        node.solved = False
        st = self.status[node.node_id]
        ap = self._aperture(node)
        if len(ap) < MIN_APERTURE_RANGES and node.tdoas:
            return self._enter_from_tdoas(node, now)
        if len(ap) < MIN_APERTURE_RANGES:
            st.reason = f"not localisable yet: {len(ap)} ranges to localised nodes"
            return False
        node.solved = True
        sol = self._solve(node, ap)
        if sol is None:
            st.reason = "not localisable yet: no solution fits the ranges"
            return False
        sol = _with_inherited_error(sol, node)
        decision = self.mirror.resolve(
            node.node_id,
            sol,
            ap,
            _end_sigmas(node),
            lambda p, v: self._refit(node, ap, sol, p, v),
            now,
        )
        st.mirror = decision.report
        if decision.contradiction is not None:
            self.counts["entry attempts whose ranges contradict a region"] += 1
            self.warn(
                f"region {decision.contradiction} contradicts the ranges of '{node.node_id}': "
                "no solution in it passes the chi-square test; the ranges decide alone"
            )
        if decision.chosen is None:
            # the fit's own tests say first what else is open (an undetermined direction)
            st.ambiguous = False
            self._accept(node, replace(sol, ambiguous=True, runner_up_p=sol.world_p), ap, now)
            if st.ambiguous:
                st.reason = decision.reason
            return False
        return self._accept(node, decision.chosen, ap, now)

    def _refit(
        self,
        node: PendingNode,
        ap: Aperture,
        like: LvSolution,
        guess_p: np.ndarray,
        guess_v: np.ndarray,
    ) -> LvSolution | None:
        """The fit of the same model as `like` (static or moving) started at one guess only:
        a mirror hypothesis of the aperture."""
        z_fixed = float(np.median([z for _, z, _ in node.altitudes])) if node.altitudes else None
        static = not np.any(like.cov[3:, 3:])
        sol = solve_lv(
            ap,
            like.t_ref,
            z_fixed=z_fixed,
            guess_p=guess_p,
            guess_v=None if static else guess_v,
            static=static,
            multi_start=False,
            vel_sigma_mps=None if static else self.config.init.vel_sigma_mps / 2,
            max_speed_mps=None if static else MAX_INDOOR_SPEED_MPS,
        )
        return _with_inherited_error(sol, node) if sol is not None else None

    def _solve(self, node: PendingNode, ap: Aperture) -> LvSolution | None:
        """Model selection at entry: the node is taken as moving only if a constant-velocity
        fit explains the aperture clearly better than a static one."""
        z_fixed = float(np.median([z for _, z, _ in node.altitudes])) if node.altitudes else None
        t_mid = float(0.5 * (ap.t_s.min() + ap.t_s.max()))
        still = solve_lv(ap, t_mid, z_fixed=z_fixed, static=True)
        if node.node_id in self.fixed_nodes:
            return still
        moving = solve_lv(
            ap,
            t_mid,
            z_fixed=z_fixed,
            guess_p=still.world_p if still is not None else None,
            vel_sigma_mps=self.config.init.vel_sigma_mps / 2,
            max_speed_mps=MAX_INDOOR_SPEED_MPS,
            multi_start=still is None,
        )
        if still is None or (
            moving is not None and still.cost - moving.cost > self.config.init.moving_delta_cost
        ):
            return moving
        return still

    def _accept(self, node: PendingNode, sol: LvSolution, ap: Aperture, now: float) -> bool:
        """Entry is decided by the fit's information alone: its ranges agree (chi-square),
        its covariance is small enough that the range model is linear across it, and no
        second solution fits nearly as well. A height left open by anchors near one plane
        does not hold back a determined horizontal position: the node enters with that
        height's own large sigma, and its status names the open direction."""
        st = self.status[node.node_id]
        doubt = sol.inconsistency()
        if doubt is not None:
            st.reason = f"not localisable yet: {doubt}"
            return False
        direction, sigma_m = sol.weakest_direction()
        bound_m = _linear_sigma_bound_m(sol, ap)
        nearest_m = float(np.linalg.norm(ap.world_c - sol.world_p, axis=1).min())
        open_height = (
            abs(direction[2]) > VERTICAL_COS
            and sol.sigma_p_m <= bound_m
            # within the nearest range the ranges bound the height; beyond, only a mirror
            # across a horizontal plane of other ends leaves the horizontal position known
            # (a line of other ends leaves a ring: nothing is determined)
            and (sigma_m <= nearest_m or _horizontal_plane(ap))
        )
        st.undetermined, st.undetermined_sigma_m = None, None
        if sigma_m > bound_m:
            st.undetermined = [round(float(c), 3) for c in canonical(direction)]
            st.undetermined_sigma_m = round(sigma_m, 2)
            if not open_height:
                st.reason = (
                    f"not localisable yet: direction {fmt_vec(canonical(direction), 2)} is "
                    f"undetermined (sigma {sigma_m:.1f} m, needs {bound_m:.1f} m)"
                )
                return False
        st.ambiguous = sol.ambiguous
        if sol.ambiguous:
            assert sol.runner_up_p is not None
            st.reason = (
                "not localisable yet: ambiguous, a mirror solution fits at "
                f"{fmt_vec(sol.runner_up_p, 1)}"
            )
            return False
        undetermined = (st.undetermined, st.undetermined_sigma_m)
        self._enter(node, sol)
        reason = "entered from a synthetic aperture"
        if st.undetermined is not None:
            reason += f" (height undetermined: sigma {sigma_m:.1f} m)"
        self._now_tracking(node.node_id, now, reason)
        st.undetermined, st.undetermined_sigma_m = undetermined
        self.counts["nodes entered from an aperture"] += 1
        return True

    def _enter_from_tdoas(self, node: PendingNode, now: float) -> bool:
        """A tag that hears only TDoAs between anchors enters from the robust constant-
        velocity fit of its newest `ENTRY_WINDOW_S` of TDoAs, thinned to `ENTRY_MAX_TDOAS`
        (most of them fit, chi-square), with the
        fit's covariance inflated as an aperture's is and its velocity of
        `init.vel_sigma_mps`; then those TDoAs and its heights go into the graph."""
        cfg = self.config.init
        anchors = self.builder.anchor_positions()
        newest = node.tdoas[-1][0]
        used = entry_rows([row for row in node.tdoas if row[0] >= newest - ENTRY_WINDOW_S])
        z = float(np.median([z for _, z, _ in node.altitudes])) if node.altitudes else None
        tdoa_model = MODELS["tdoa"]
        fix = solve_tdoa_position(
            np.array([anchors[r.a] for _, r in used]),
            np.array([anchors[r.b] for _, r in used]),
            np.array([r.tdoa for _, r in used]),
            np.array([self._sigma(tdoa_model, r) for _, r in used]),
            z,
            np.array([t for t, _ in used]),
        )
        st = self.status[node.node_id]
        node.solved = True
        if fix is None:
            st.reason = f"not localisable yet: {len(used)} TDoAs do not fit one track"
            return False
        if fix.ambiguous:
            assert fix.runner_up_p is not None
            st.reason = (
                "not localisable yet: ambiguous, its TDoAs fit at "
                f"{fmt_vec(fix.world_p, 1)} and at {fmt_vec(fix.runner_up_p, 1)}"
            )
            return False
        z_floor_m = self.config.altitude.sigma_m if z is not None else 1.0
        cov = entry_prior(fix.cov_p, cfg.prior_inflation, cfg.min_prior_sigma_m, z_floor_m)
        t0 = used[0][0]
        world_v = fix.world_v if fix.world_v is not None else np.zeros(3)
        t_mid = 0.5 * (used[0][0] + used[-1][0])
        self.builder.start_chain(
            node.node_id,
            t0,
            fix.world_p + (t0 - t_mid) * world_v,
            world_v,
            cov,
            cfg.vel_sigma_mps,
            self._motion(node.node_id),
        )
        # the few ranges it had go in too
        self._replay(node, t0, [r for _, r in used] + [rec for *_, rec in node.ranges])
        self._now_tracking(node.node_id, now, "entered from its TDoAs")
        self.counts["nodes entered from TDoAs"] += 1
        return True

    def _sigma(self, model: MeasurementModel, record: Record) -> float:
        """A record's sigma (or its model's default); a TDoA is of UWB arrivals as a range
        is, so it gets the range's floor and, in quadrature, its NLOS and multipath term."""
        sigma = float(getattr(record, "sigma", None) or model.default_sigma)
        if isinstance(record, Tdoa):
            cfg = self.config.range
            return float(np.hypot(max(sigma, cfg.sigma_floor_m), cfg.extra_sigma_m))
        return sigma

    def _enter(self, node: PendingNode, sol: LvSolution) -> None:
        """Open the chain at the aperture's first range with a weak prior from the solution,
        then replay the buffered ranges and heights into the graph as ordinary factors."""
        cfg = self.config.init
        t0 = node.ranges[0][0]
        # a height from the node's own altitude records, or none (the fit's own z sigma)
        z_sigma_m = self.config.altitude.sigma_m if node.altitudes else 0.0
        p0 = sol.world_p + (t0 - sol.t_ref) * sol.world_v
        cov_p = entry_prior(sol.cov, cfg.prior_inflation, cfg.min_prior_sigma_m, z_sigma_m)
        # an open height is still within the nearest range of the fit's own
        nearest_m = float(np.linalg.norm(node_other_ends(node) - sol.world_p, axis=1).min())
        cov_p[2, 2] = min(cov_p[2, 2], nearest_m**2)
        self.builder.start_chain(
            node.node_id, t0, p0, sol.world_v, cov_p, cfg.vel_sigma_mps, self._motion(node.node_id)
        )
        self._replay(node, t0, [rec for *_, rec in node.ranges])

    def _replay(self, node: PendingNode, t0: float, measured: list[Range | Tdoa]) -> None:
        """A node that just entered at `t0`: its buffered measurements and its heights since
        go into the graph as ordinary factors, in time order."""
        self.pending.pop(node.node_id, None)
        replay: list[Range | Tdoa | Altitude] = list(measured)
        replay += [Altitude(t, node.node_id, z, sig) for t, z, sig in node.altitudes if t >= t0]
        for record in sorted(replay, key=lambda r: r.t):
            self.ingest(record)

    def retire_lost(self, now: float) -> list[str]:
        """Drop the chains of nodes silent for `lost_s`, or silent so long that their motion
        model cannot bridge it: the predicted position sigma over the silence exceeds
        `bridge_sigma_m` (a fast node after a gap re-enters from its next fix or aperture
        instead of being relinearised from a stale guess). They re-enter when heard again."""
        silent = [n for n in self.builder.chains if self._cannot_bridge(n, now)]
        return [
            self._retire(n, f"no measurement since t={self.last_measured[n]:.2f}") for n in silent
        ]

    def _cannot_bridge(self, node_id: str, now: float) -> bool:
        dt = now - self.last_measured.get(node_id, now)
        if elapsed_exceeds(0.0, dt, self.config.online.lost_s):
            return True
        chain = self.builder.chains[node_id]
        q_xy = float(chain.motion.q(float(np.linalg.norm(chain.newest.v[:2])), False)[0])
        return q_xy * dt**3 / 3.0 > self.config.online.bridge_sigma_m**2

    def _retire(self, node_id: str, reason: str) -> str:
        self.builder.drop_chain(node_id)
        self.turns.forget(node_id)
        st = self.status[node_id]
        st.state, st.reason = "lost", reason
        return node_id

    def _aperture(self, node: PendingNode) -> Aperture:
        """The node's buffered ranges, with the other ends where the graph now puts them."""
        if not node.ranges:
            empty = np.zeros(0)
            return Aperture(empty, np.zeros((0, 3)), empty, empty)
        rows = [
            (t, self.builder.predict(other, t) if self.builder.has(other) else c, rec.range, s)
            for t, other, c, s, _, rec in node.ranges
        ]
        t, c, r, s = zip(*rows, strict=True)
        sigma = np.hypot(np.array(s), self.config.init.other_sigma_m)
        return Aperture(np.array(t), np.array(c), np.array(r), sigma)

    def report(self) -> list[NodeStatus]:
        return sorted(self.status.values(), key=lambda s: (s.state != "tracking", s.node_id))


def _entry_priority(node: PendingNode) -> tuple[int, int, float, float]:
    """Best-determined first: the most ranges in its aperture (a real node soon has tens, an
    ID heard once a few), then the most distinct other ends, then the longest waiting."""
    ends = {other for _, other, *_ in node.ranges}
    return (-len(node.ranges), -len(ends), node.last_attempt_t, node.first_t)


def entry_rows(rows: list[Row]) -> list[Row]:
    """At most `ENTRY_MAX_TDOAS` of `rows`, evenly spaced, the newest kept."""
    step = int(np.ceil(len(rows) / ENTRY_MAX_TDOAS))
    return rows[::-1][::step][::-1] if step > 1 else rows


def entry_prior(
    fit_cov: np.ndarray, inflation: float, floor_xy_m: float, floor_z_m: float
) -> np.ndarray:
    """Position prior of a node entering: the fit's own position covariance inflated, never
    tighter than `floor_xy_m` horizontally nor `floor_z_m` in height (the altitude it was
    fixed to)."""
    cov = inflation**2 * fit_cov[:3, :3]
    cov[0, 0] = max(cov[0, 0], floor_xy_m**2)
    cov[1, 1] = max(cov[1, 1], floor_xy_m**2)
    cov[2, 2] = max(cov[2, 2], floor_z_m**2)
    return cov


def _with_inherited_error(sol: LvSolution, node: PendingNode) -> LvSolution:
    """The fit's covariance plus the error the node inherits from its other ends: an other
    end's own position error is common to all its ranges, so more ranges do not average it
    away (a UAV's GPS bias moves every node fitted from it). Independent other ends combine
    as information, each counted once."""
    sigma_by_end = {other: s for _, other, _, _, s, _ in node.ranges}
    if not sigma_by_end or min(sigma_by_end.values()) <= 0.0:
        return sol  # an exact end (an anchor) carries no common error
    inherited_var = 1.0 / sum(1.0 / s**2 for s in sigma_by_end.values())
    cov = sol.cov.copy()
    axes = 2 if sol.cov[2, 2] == 0.0 else 3  # a height fixed from altitude stays fixed
    cov[:axes, :axes] += inherited_var * np.eye(axes)
    return replace(sol, cov=cov)


def _walkable(turn: Turn) -> bool:
    """Both legs of a detected turn at an indoor node's speeds."""
    legs = (turn.world_v_before[:2], turn.world_v_after[:2])
    return all(float(np.linalg.norm(v)) <= MAX_INDOOR_SPEED_MPS for v in legs)


def _end_sigmas(node: PendingNode) -> np.ndarray:
    """Per buffered range (the aperture's rows): its other end's own position sigma (m)."""
    return np.array([s for _, _, _, _, s, _ in node.ranges], float)


def node_other_ends(node: PendingNode) -> np.ndarray:
    """Where the other ends of a pending node's ranges were when heard (n x 3)."""
    return np.array([c for _, _, c, *_ in node.ranges]).reshape(-1, 3)


def _horizontal_plane(ap: Aperture) -> bool:
    """The aperture's other ends span a plane (not a line), and it is horizontal."""
    ends = {str(i): c for i, c in enumerate(ap.world_c)}
    geometry = anchor_geometry(ends, float(np.median(ap.sigma_m)))
    return geometry.rank == 2 and abs(float(geometry.world_axes[2][2])) > VERTICAL_COS


def _linear_sigma_bound_m(sol: LvSolution, ap: Aperture) -> float:
    """The largest position sigma at which the fit's Gaussian is still a fair description:
    across the 95 % region where the node likely is (2 sigma), the range model's curvature
    error, (2 sigma)^2 / (2 d) at the nearest other end d, stays within one range sigma."""
    d_m = np.linalg.norm(ap.world_c - sol.world_p, axis=1)
    return float(np.sqrt(2.0 * max(float(d_m.min()), 0.0) * float(np.median(ap.sigma_m)))) / 2.0
