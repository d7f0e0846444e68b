"""TrackIO in the estimator (`fgloc.estimator.policy.Plugin`): its two turn detectors, the
mirror hypotheses at entry and the regions that judge them, and the silence monitors.

Turns (§3.1.2): the likelihood-ratio test of one velocity change (`turns.py`, the "glr"
detector) and, beside it (`motion.turn_jump_check`) or alone ("innovation"), a jump of a
node's range innovations; a detected turn raises the node's motion noise for
`motion.turn_hold_s` instead of cutting the aperture, and the test's break is handed to the
solver, which loosens the motion priors there. A leg faster than walking is no turn."""

from __future__ import annotations

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Fix, Record, Region
from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.initialize import Aperture, LvSolution
from fgloc.estimator.lifecycle import MAX_INDOOR_SPEED_MPS
from fgloc.estimator.policy import EntryChoice, Plugin, RangeInnovation, Refit
from fgloc.systems.trackio.anchor_offset import AnchorOffsets, describe, report
from fgloc.systems.trackio.mirror import MirrorResolver
from fgloc.systems.trackio.silence import Silence
from fgloc.systems.trackio.turns import Turn, TurnDetector, TurnTestConfig


class TrackioPlugin(Plugin):
    def __init__(self, config: EstimatorConfig, host: Frontend) -> None:
        self.config, self.host = config, host
        self.turn_events: list[tuple[str, float]] = []  # (node, t) where a detected turn began
        self.maneuver_events: list[tuple[str, float]] = []  # innovation jumps beside the test
        self.innovation_mean: dict[str, tuple[float, float]] = {}  # (mean, mean square change)
        motion = config.motion
        self.innovation_correlation = ResidualCorrelation(config.range.kernel_k)
        self.turns = TurnDetector(
            TurnTestConfig(
                window_s=motion.turn_window_s,
                p_false=motion.turn_p_false,
                calibrate=motion.turn_scale == "estimated",
            )
        )
        # a UAV whose fixes stop, an anchor nobody ranges any more: reported, not fatal
        self.fix_silence = Silence("fix", config.online.silence_s)
        self.anchor_silence = Silence("range to anchor", config.online.silence_s)
        self.mirror = MirrorResolver()  # regions, and the mirror hypotheses at entry
        self.anchor_offsets = AnchorOffsets()  # beacons off their survey
        self._offset_reports: dict[str, int] = {}

    # -- records and silences ------------------------------------------------------------------

    @staticmethod
    def routes(record: Record) -> tuple[str, ...] | None:
        """A region is part of the world: every graph's entries choose between mirrors by it."""
        return () if isinstance(record, Region) else None

    def take(self, record: Record) -> bool:
        if not isinstance(record, Region):
            return False
        self.mirror.add_region(record)
        self.host.counts["used: region"] += 1
        return True

    def observe_time(self, t: float) -> None:
        self.fix_silence.seen(t)
        self.anchor_silence.seen(t)

    def heard_fix(self, rec: Fix) -> None:
        self.fix_silence.heard(rec.id, rec.t)

    def heard_anchor(self, node_id: str, t: float) -> None:
        self.anchor_silence.heard(node_id, t)

    def warnings(self) -> list[str]:
        return self.fix_silence.messages() + self.anchor_silence.messages()

    # -- entry ---------------------------------------------------------------------------------

    def choose_entry(
        self,
        node_id: str,
        sol: LvSolution,
        ap: Aperture,
        end_sigma_m: np.ndarray,
        refit: Refit,
        now: float,
    ) -> EntryChoice | None:
        """The mirror hypotheses of the aperture, judged by the ranges, the regions and the
        sequential test (`mirror.py`); a region the ranges contradict is warned about."""
        decision = self.mirror.resolve(node_id, sol, ap, end_sigma_m, refit, now)
        if decision.contradiction is not None:
            self.host.counts["entry attempts whose ranges contradict a region"] += 1
            self.host.warn(
                f"region {decision.contradiction} contradicts the ranges of '{node_id}': "
                "no solution in it passes the chi-square test; the ranges decide alone"
            )
        return decision

    def retire(self, node_id: str) -> None:
        self.turns.forget(node_id)

    # -- turns ---------------------------------------------------------------------------------

    def history(self, kind: str) -> list[tuple[str, float]]:
        return list({"turn": self.turn_events, "maneuver": self.maneuver_events}.get(kind, []))

    def innovation(self, t: float, movers: tuple[str, ...], evidence_m: float) -> None:
        # with the likelihood-ratio test of turns, this one stays: it catches what a test
        # of one velocity change does not (a state gone stale over a gap, re-entry, TDoA)
        motion = self.config.motion
        if motion.turn_detector == "innovation" or (
            motion.turn_detector == "glr" and motion.turn_jump_check
        ):
            for node_id in movers:
                if node_id in self.host.builder.chains:
                    self._maneuver(node_id, t, evidence_m)

    def range_innovation(self, seen: RangeInnovation) -> None:
        self._anchor_range(seen)
        if self.config.motion.turn_detector == "glr":
            rec = seen.rec
            self.innovation_correlation.observe(
                rec.a, rec.b, seen.innovation, seen.sigma_innovation
            )
            self._turn_samples(seen)

    def _anchor_range(self, seen: RangeInnovation) -> None:
        """A range to a beacon: to its offset fit (`anchor_offset`); the beacons judged every
        few seconds, a suspect reported in its status and warned about."""
        rec, anchors = seen.rec, self.host.builder.anchors
        ends = [(a, n) for a, n in ((rec.a, rec.b), (rec.b, rec.a)) if a in anchors]
        if len(ends) != 1 or ends[0][1] in anchors:
            return
        anchor, node = ends[0]
        d = seen.predicted[node] - seen.predicted[anchor]
        norm = float(np.linalg.norm(d))
        if norm < 1e-6:
            return
        offsets = self.anchor_offsets
        offsets.observe(anchor, rec.t, d / norm, seen.innovation, seen.sigma_innovation)
        if not offsets.due(rec.t):
            return
        for name, found in offsets.judge().items():
            count = self._offset_reports[name] = self._offset_reports.get(name, 0) + 1
            self.host.counts["anchors off their survey (offset fitted to their ranges)"] += 1
            self.host.status[name].checks["anchor_offset"] = report(name, found, rec.t, count)
            self.host.warn(describe(name, found))

    def _turn_samples(self, seen: RangeInnovation) -> None:
        """Each moving end's range to the other end's prediction (its variance: the
        innovation's), for the turn test; a node whose test is due is tested
        (`fgloc.systems.trackio.turns`)."""
        host, rec, sigma = self.host, seen.rec, seen.sigma
        predicted, var_h = seen.predicted, seen.var_h
        for node_id, other in ((rec.a, rec.b), (rec.b, rec.a)):
            if node_id not in host.builder.chains or node_id in host.fixed_nodes:
                continue
            sigma_pair = float(np.hypot(sigma, np.sqrt(var_h[other])))
            self.turns.add(node_id, rec.t, predicted[other], rec.range, sigma_pair, other)
            # a node that just entered is still converging: its first window is no test
            since = host.tracking_since.get(node_id, rec.t)
            settled = elapsed_reaches(since, rec.t, self.turns.config.window_s)
            if settled and self.turns.due(node_id, rec.t):
                world_p, world_v = host.builder.chains[node_id].predict(rec.t)
                factor = self.innovation_correlation.variance_factor(node_id)
                turn = self.turns.test(node_id, rec.t, world_p, world_v, factor)
                if turn is not None and not _walkable(turn):
                    # a leg faster than anyone walks: the ranges disagree for another reason
                    # (a stale state after a gap, another node's error), not a turn
                    host.counts["turn tests set aside: a leg faster than walking"] += 1
                elif turn is not None:
                    self._turned(node_id, turn.t_s)
                    half = self.turns.config.break_step_s
                    host.motion_break(node_id, turn.break_t_s - half, turn.break_t_s + half)

    def _turned(self, node_id: str, t: float, by_innovation: bool = False) -> None:
        """A detected turn (or, beside the likelihood-ratio test, a jump of the range
        innovations: a stale state, kept apart in `maneuver_events`): the node's motion noise
        is raised for `turn_hold_s`."""
        chain = self.host.builder.chains[node_id]
        if t > chain.turn_until:
            if by_innovation and self.config.motion.turn_detector == "glr":
                self.host.counts["innovation jumps (motion noise raised)"] += 1
                self.maneuver_events.append((node_id, t))
            else:
                self.host.counts["turns detected"] += 1
                self.turn_events.append((node_id, t))
        chain.turn_until = t + self.config.motion.turn_hold_s

    def _maneuver(self, node_id: str, t: float, innovation_m: float) -> None:
        """Turn detection: the innovation's departure from its slowly varying mean (the link's
        NLOS bias), smoothed; above the threshold the node's motion noise is raised."""
        if node_id in self.host.fixed_nodes:
            return
        cfg = self.config.motion
        mean, change = self.innovation_mean.get(node_id, (innovation_m, 0.0))
        d = min(abs(innovation_m - mean), 5.0)
        change = cfg.turn_alpha * d * d + (1 - cfg.turn_alpha) * change
        mean = cfg.bias_alpha * innovation_m + (1 - cfg.bias_alpha) * mean
        self.innovation_mean[node_id] = (mean, change)
        if change > cfg.turn_threshold_m**2:
            self._turned(node_id, t, by_innovation=True)


def _walkable(turn: Turn) -> bool:
    """Both legs of a detected turn at an indoor node's speeds."""
    legs = (turn.world_v_before[:2], turn.world_v_after[:2])
    return all(float(np.linalg.norm(v)) <= MAX_INDOOR_SPEED_MPS for v in legs)
