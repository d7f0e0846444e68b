"""From records to graph additions, shared by the online tracker and the batch smoother.

A node enters the graph when it can be localised: from its first absolute fix, or from a
synthetic aperture of ranges to nodes already known (the location-velocity solver). Until
then its ranges are buffered and its status says why it is waiting. Ranges between known
nodes go straight into the graph, weighed and gated on their innovation against the
prediction. What a localisation system adds (TrackIO's turn detectors and mirror
hypotheses, PnPLoc's overheard exchanges, anchor selection and TDoA-only entry) comes in
through the plug-ins it is given (`policy.Plugin`); the frontend names no system.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from factors import huber_weight
from factors.registry import MeasurementModel, model_of
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import (
    TYPE_NAMES,
    Altitude,
    Anchor,
    Fix,
    Range,
    Record,
    Tdoa,
    record_time,
)
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.geometry import anchor_geometry, canonical, fmt_vec
from fgloc.estimator.graph import AddResult, GraphBuilder, MotionModel
from fgloc.estimator.initialize import Aperture, LvSolution, solve_lv
from fgloc.estimator.pending import (
    PendingNode,
    end_sigmas,
    entry_prior,
    entry_priority,
    fixed_height,
    node_other_ends,
    with_inherited_error,
)
from fgloc.estimator.policy import EntryChoice, Plugin, PluginFactory

MAX_INDOOR_SPEED_MPS = 3.5
MIN_APERTURE_RANGES = 4  # the fewest with a residual degree of freedom for a 3-D point
MANY_PENDING = 100  # this many nodes waiting to enter is warned about (junk IDs?)
PUT_OFF = "entry attempts put off (init.solves_per_round)"
# a smoother (no budget) solves at most this many entries a round once more nodes wait than
# one a round would reach: thousands of junk IDs worth a solve each cost bounded time
OVERLOADED_SOLVES = 1
VERTICAL_COS = 0.9  # a weakest direction within 26 degrees of vertical is a height
PREDICTION_SIGMA_M = 0.3  # least uncertainty of a predicted position, for robust weights
GATE_CHI2_1DOF = 23.9  # chi-square, 1 dof, p = 1e-6: a range this unlikely is not the node's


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
        # (node, from, to): the span of a detected turn's break, not yet acted on
        self.turn_breaks: list[tuple[str, float, float]] = []
        self.last_measured: dict[str, float] = {}
        self.tracking_since: dict[str, float] = {}
        self.anchor_warning: str | None = None
        # ranges the gate dropped, kept (when a list) for a smoother to judge again at the end
        self.gated: list[tuple[Range, float]] | None = None
        # this round's ranges that failed the innovation test, for the viewer (taken by the
        # tracker each round)
        self.round_outliers: list[RangeResidual] = []
        self._warnings: list[str] = []
        self.altitude_nodes: set[str] = set()  # nodes with a height of their own
        self.plugins: list[Plugin] = [make(config, self) for make in plugins]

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
            self._fix(record)
        elif isinstance(record, Altitude):
            self._altitude(record)
        elif isinstance(record, Anchor):
            self._anchor(record)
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
                self._touch(node_id, t)
        if not all(self.builder.has(n) for n in nodes):
            if isinstance(record, Tdoa) and self._to_anchors_of_pending(nodes):
                self.pending[nodes[0]].tdoas.append((t, record))
                self.counts["buffered: tdoa"] += 1
                return
            self.counts[f"unused: {model.kind} before its nodes are localised"] += 1
            return
        sigma, weight = self.record_sigma(model, record), 1.0
        if isinstance(record, Tdoa):
            if not all(plugin.admits_tdoa(record, t) for plugin in self.plugins):
                return
            gated = self._tdoa_weight(record, sigma)
            if gated is None:
                return
            for plugin in self.plugins:
                sigma = plugin.tdoa_sigma(record, t, sigma)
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
        quiet = [w for plugin in self.plugins for w in plugin.warnings()]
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
        for plugin in self.plugins:
            plugin.heard_fix(rec)
        sigma = np.broadcast_to(np.asarray(rec.sigma, float), (3,))
        z = np.asarray(rec.xyz, float)
        if rec.id in self.builder.chains:
            self._count(self.builder.add_fix(rec.t, rec.id, z, sigma), "fix")
            self.last_measured[rec.id] = rec.t
            return
        cov = np.diag(sigma**2)
        vel_sigma = self.config.init.vel_sigma_mps
        self.builder.start_chain(
            rec.id, rec.t, z, np.zeros(3), cov, vel_sigma, self.motion_of(rec.id)
        )
        self.now_tracking(rec.id, rec.t, "entered from its absolute fix")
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
                for plugin in self.plugins:
                    plugin.heard_anchor(node_id, rec.t)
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
        var_h = {n: self.prediction_var(n, rec.t) for n in (rec.a, rec.b)}
        innovation = rec.range - float(np.linalg.norm(world_p[rec.a] - world_p[rec.b]))
        sigma_innovation = float(np.sqrt(sigma**2 + var_h[rec.a] + var_h[rec.b]))
        weight = self._innovation_weight(
            "range", innovation, sigma, sigma_innovation, rec.t, (rec.a, rec.b)
        )
        for plugin in self.plugins:
            plugin.range_innovation(rec, sigma, world_p, var_h, innovation, sigma_innovation)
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

    def geometry(self, node_id: str, world_p: np.ndarray) -> dict[str, object]:
        """What the plug-ins add to a node's estimate at `world_p` (PnPLoc: its GDOP)."""
        out: dict[str, object] = {}
        for plugin in self.plugins:
            out |= plugin.estimate_extra(node_id, world_p)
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
                + float(grad_tag[:2] @ grad_tag[:2]) * self.prediction_var(rec.tag, rec.t)
                + float(grad_a[:2] @ grad_a[:2]) * self.prediction_var(rec.a, rec.t)
                + float(grad_b[:2] @ grad_b[:2]) * self.prediction_var(rec.b, rec.t)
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
        for plugin in self.plugins:
            plugin.innovation(t, movers, turn_evidence)
        return huber_weight(innovation, sigma_innovation, self.config.range.kernel_k)

    def _own(self, node_id: str) -> bool:
        """A node this graph estimates: not an anchor, nor another graph's node."""
        return node_id not in self.builder.anchors and node_id not in self.builder.externals

    def prediction_var(self, node_id: str, t: float) -> float:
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

    # -- node lifecycle ----------------------------------------------------------------------

    def motion_of(self, node_id: str) -> MotionModel:
        return MotionModel.of_node(self.config.motion, node_id, node_id in self.fixed_nodes)

    def now_tracking(self, node_id: str, t: float, reason: str) -> None:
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
            queue.sort(key=entry_priority)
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
            for plugin in self.plugins:
                if (entered := plugin.enter(node, now)) is not None:
                    return entered
        if len(ap) < MIN_APERTURE_RANGES:
            st.reason = f"not localisable yet: {len(ap)} ranges to localised nodes"
            return False
        node.solved = True
        sol = self._solve(node, ap)
        if sol is None:
            st.reason = "not localisable yet: no solution fits the ranges"
            return False
        sol = with_inherited_error(sol, node)
        decision = self._choose(node, sol, ap, now)
        st.mirror = decision.report
        if decision.chosen is None:
            # the fit's own tests say first what else is open (an undetermined direction)
            st.ambiguous = False
            self._accept(node, replace(sol, ambiguous=True, runner_up_p=sol.world_p), ap, now)
            if st.ambiguous:
                st.reason = decision.reason
            return False
        return self._accept(node, decision.chosen, ap, now)

    def _choose(self, node: PendingNode, sol: LvSolution, ap: Aperture, now: float) -> EntryChoice:
        """The first plug-in's choice among the fits the node could enter with (TrackIO's
        mirror hypotheses), else the fit itself."""
        for plugin in self.plugins:
            choice = plugin.choose_entry(
                node.node_id,
                sol,
                ap,
                end_sigmas(node),
                lambda p, v: self._refit(node, ap, sol, p, v),
                now,
            )
            if choice is not None:
                return choice
        return EntryChoice(sol)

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
        z_fixed = fixed_height(node)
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
        return with_inherited_error(sol, node) if sol is not None else None

    def _solve(self, node: PendingNode, ap: Aperture) -> LvSolution | None:
        """Model selection at entry: the node is taken as moving only if a constant-velocity
        fit explains the aperture clearly better than a static one."""
        z_fixed = fixed_height(node)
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
        self.now_tracking(node.node_id, now, reason)
        st.undetermined, st.undetermined_sigma_m = undetermined
        self.counts["nodes entered from an aperture"] += 1
        return True

    def record_sigma(self, model: MeasurementModel, record: Record) -> float:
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
            node.node_id,
            t0,
            p0,
            sol.world_v,
            cov_p,
            cfg.vel_sigma_mps,
            self.motion_of(node.node_id),
        )
        self.replay(node, t0, [rec for *_, rec in node.ranges])

    def replay(self, node: PendingNode, t0: float, measured: list[Range | Tdoa]) -> None:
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
        for plugin in self.plugins:
            plugin.retire(node_id)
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
