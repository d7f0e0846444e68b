"""PnPLoc in the estimator (`fgloc.estimator.policy.Plugin`): a tag's overheard exchanges
between anchors become TDoAs (eq. 3), its TDoAs are kept to its best-GDOP anchors and weighed
by the errors they share, a tag that hears only TDoAs enters from them, and every estimate
of a tag says the GDOP of its anchors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from factors.registry import MODELS
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Record, Tdoa, TwrOverheard
from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.geometry import fmt_vec
from fgloc.estimator.lifecycle import MAX_INDOOR_SPEED_MPS
from fgloc.estimator.pending import PendingNode, entry_prior, fixed_height
from fgloc.estimator.policy import Plugin
from fgloc.systems.pnploc.anchor_check import AnchorCheck
from fgloc.systems.pnploc.arrivals import anchor_residuals
from fgloc.systems.pnploc.entry import ENTRY_WINDOW_S, entry_rows, solve_tdoa_position
from fgloc.systems.pnploc.gdop import gdop
from fgloc.systems.pnploc.misfit import Misfits
from fgloc.systems.pnploc.overheard import Rejected, tdoa_from_overheard
from fgloc.systems.pnploc.selection import AnchorSelection
from fgloc.systems.pnploc.sharing import ArrivalSharing
from fgloc.systems.pnploc.turns import TdoaTurns, turn_q

TURN_MIN_SPEED_SHARE = 0.5  # of motion.speed_ref_mps: slower tags are not tested for turns


class PnplocPlugin(Plugin):
    def __init__(self, config: EstimatorConfig, host: Frontend) -> None:
        self.config, self.host = config, host
        self.sharing = ArrivalSharing(config.tdoa.coherence_s)
        tdoa = config.tdoa
        self.selection = (
            AnchorSelection(tdoa.max_anchors, tdoa.coherence_s) if tdoa.max_anchors else None
        )
        # the anchor check over every tag's TDoAs: an anchor off its survey is off for all
        self.check = AnchorCheck() if tdoa.anchor_check else None
        self._batches: dict[str, list[tuple[float, str, str, float]]] = {}
        self._warned: list[str] = []
        self.turns = TdoaTurns(config.online.round_period_s) if tdoa.turn_test else None
        self.misfits = Misfits()
        self._misfit: set[str] = set()  # tags to re-enter at their next TDoA
        self._replaying: str | None = None  # the tag whose entry's TDoAs are going in
        self.turn_events: list[tuple[str, float]] = []

    @staticmethod
    def routes(record: Record) -> tuple[str, ...] | None:
        """An overheard exchange goes to its tag's graph, which turns it into a TDoA."""
        return (record.tag, record.a, record.b) if isinstance(record, TwrOverheard) else None

    def take(self, record: Record) -> bool:
        """An exchange between anchors a tag overheard: its TDoA (PnPLoc eq. 3, rho_AB from
        the anchors' positions where known) goes on as a `tdoa` record; an impossible one is
        counted by its fault."""
        if not isinstance(record, TwrOverheard):
            return False
        out = tdoa_from_overheard(record, self.host.builder.anchor_positions())
        if isinstance(out, Rejected):
            self.host.counts[f"unused: twr_overheard with {out.kind}"] += 1
            return True
        self.host.counts["converted: twr_overheard to tdoa"] += 1
        self.host.ingest(out)
        return True

    def admits_tdoa(self, rec: Tdoa, t: float) -> bool:
        """Anchor selection (`TdoaConfig`): heard strongly enough, neither end set aside by
        the anchor check, and among the tag's best-GDOP anchors; what is dropped is
        counted."""
        cfg, builder = self.config.tdoa, self.host.builder
        if rec.tag in self._misfit:
            self._misfit.discard(rec.tag)
            node = self.misfits.reenter(self.host, rec.tag, t)
            node.tdoas.append((t, rec))  # this one waits with the others
            return False
        if cfg.min_rx_dbm is not None and rec.rx_dbm is not None and rec.rx_dbm < cfg.min_rx_dbm:
            self.host.counts["dropped: tdoa heard below tdoa.min_rx_dbm"] += 1
            return False
        if rec.tag not in builder.chains or (self.selection is None and self.check is None):
            return True
        anchors = builder.anchor_positions()
        if rec.a not in anchors or rec.b not in anchors:
            return True
        here = builder.predict(rec.tag, t)
        if self.check is not None and not self._checked(rec, t, here, anchors):
            self.host.counts["dropped: tdoa with an anchor that seems off its survey"] += 1
            return False
        if self.selection is None:
            return True
        height_known = rec.tag in self.host.altitude_nodes
        if not self.selection.admits(rec.tag, rec.a, rec.b, t, here, anchors, height_known):
            self.host.counts["dropped: tdoa outside the tag's best-GDOP anchors"] += 1
            return False
        return True

    def _checked(
        self, rec: Tdoa, t: float, world_p_tag: np.ndarray, anchors: dict[str, np.ndarray]
    ) -> bool:
        """Whether neither end of the TDoA is a suspect of the anchor check: its innovation
        joins its tag's batch, and a batch a round long goes to the check as each anchor's
        residual (`arrivals.anchor_residuals`)."""
        assert self.check is not None
        to_a, to_b = anchors[rec.a] - world_p_tag, anchors[rec.b] - world_p_tag
        innovation = rec.tdoa - float(np.linalg.norm(to_b) - np.linalg.norm(to_a))
        batch = self._batches.setdefault(rec.tag, [])
        batch.append((t, rec.a, rec.b, innovation))
        if t - batch[0][0] >= self.config.online.round_period_s:
            names = sorted(anchors)
            index = {n: i for i, n in enumerate(names)}
            world = np.array([anchors[n] for n in names])
            to = world[:, :2] - world_p_tag[:2]
            q = -to / (np.linalg.norm(to, axis=1, keepdims=True) + 1e-9)
            ia = np.array([index[a] for _, a, _, _ in batch])
            ib = np.array([index[b] for _, _, b, _ in batch])
            r = np.array([x for *_, x in batch])
            sigma = self.config.range.sigma_m / np.sqrt(2.0)
            fit = anchor_residuals(ia, ib, r, q, sigma)
            if fit is not None:
                self.check.observe([names[i] for i in fit[0].tolist()], fit[1])
            batch.clear()
            for name in sorted(self.check.suspects, key=str):
                if str(name) not in self._warned:
                    self._warned.append(str(name))
                    self.host.warn(self.check.describe(name, str(name)))
        return not (self.check.suspect(rec.a) or self.check.suspect(rec.b))

    def tdoa_innovation(self, rec: Tdoa, innovation: float, sigma: float, kept: bool) -> None:
        if rec.tag == self._replaying:
            return  # its entry's own TDoAs, going in after it: neither a misfit nor a turn
        if self.config.tdoa.misfit_reentry and self.misfits.observe(
            rec, kept, self.config.online.round_period_s
        ):
            self._misfit.add(rec.tag)
        if kept:
            self._turn(rec, innovation, sigma)

    def _turn(self, rec: Tdoa, innovation: float, sigma: float) -> None:
        """A round of a walking tag's TDoAs that asks for a shift its prediction does not
        allow (a robust fit of its anchors' arrivals): the tag turned (`turns.py`); its
        motion noise is raised for `motion.turn_hold_s` and its motion
        priors over the round loosened. A tag slower than `TURN_MIN_SPEED_SHARE` of
        `motion.speed_ref_mps` is not tested: a still tag's shift is more often its NLOS
        changing than a start (which its motion noise, growing with its speed, follows); nor
        one that entered less than `motion.turn_window_s` ago, whose velocity is still
        converging."""
        host = self.host
        if self.turns is None or rec.tag not in host.builder.chains:
            return
        chain, motion = host.builder.chains[rec.tag], self.config.motion
        # a tag that just entered is still converging (its velocity too): no test for a window
        since = host.tracking_since.get(rec.tag, rec.t)
        walking = float(np.linalg.norm(chain.newest.v[:2])) >= (
            TURN_MIN_SPEED_SHARE * motion.speed_ref_mps
        )
        if not walking or not elapsed_reaches(since, rec.t, motion.turn_window_s):
            self.turns.forget(rec.tag)  # a still tag's shift is its NLOS changing, not a turn
            return
        span = self.turns.add(rec.tag, rec.t, rec.a, rec.b, innovation, sigma)
        if span is None:
            return
        shift = self.turns.test(
            rec.tag,
            host.builder.anchor_positions(),
            host.builder.predict(rec.tag, rec.t),
            host.gate.prediction_var(rec.tag, rec.t),
        )
        if shift is None:
            return
        if float(np.linalg.norm(shift)) > 2.0 * MAX_INDOOR_SPEED_MPS * (span[1] - span[0]):
            # more than reversing at a run: the TDoAs disagree for another reason (an entry
            # gone wrong, a state gone stale), not a turn to follow
            host.counts["turn tests set aside: a shift faster than walking"] += 1
            return
        base = host.motion_of(rec.tag)
        if rec.t > chain.turn_until:
            host.counts["turns detected (a round of TDoAs shifted)"] += 1
            self.turn_events.append((rec.tag, span[0]))
            chain.motion = base
        q = max(base.q_turn_xy, chain.motion.q_turn_xy, turn_q(shift, span[1] - span[0]))
        chain.motion = replace(chain.motion, q_turn_xy=q)
        chain.turn_until = rec.t + self.config.motion.turn_hold_s
        host.motion_break(rec.tag, *span)

    def history(self, kind: str) -> list[tuple[str, float]]:
        return list(self.turn_events) if kind == "turn" else []

    def retire(self, node_id: str) -> None:
        if self.turns is not None:
            self.turns.forget(node_id)
        self.misfits.forget(node_id)
        self._misfit.discard(node_id)

    def tdoa_sigma(self, rec: Tdoa, t: float, sigma: float) -> float:
        """Its errors are shared with the tag's other TDoAs (`sharing.py`)."""
        return sigma * float(np.sqrt(self.sharing.variance_factor(rec.tag, rec.a, rec.b, t)))

    def estimate_extra(self, node_id: str, world_p: np.ndarray) -> dict[str, object]:
        """The anchors of a tag's TDoAs in its last `tdoa.coherence_s` and their GDOP at
        `world_p` (flagged beyond `tdoa.max_gdop`); {} for a node without TDoAs."""
        anchors = self.host.builder.anchor_positions()
        pairs = [(a, b) for a, b in self.sharing.pairs(node_id) if a in anchors and b in anchors]
        if not pairs:
            return {}
        value = gdop(
            world_p,
            np.array([anchors[a] for a, _ in pairs]),
            np.array([anchors[b] for _, b in pairs]),
            node_id in self.host.altitude_nodes,
        )
        out: dict[str, object] = {
            "anchors": sorted({n for pair in pairs for n in pair}),
            "gdop": round(value, 2) if np.isfinite(value) else None,
        }
        max_gdop = self.config.tdoa.max_gdop
        if max_gdop is not None and not value <= max_gdop:
            out["poor_geometry"] = True
            self.host.counts["estimates flagged: poor geometry (GDOP over tdoa.max_gdop)"] += 1
        return out

    def enter(self, node: PendingNode, now: float) -> bool | None:
        """A tag that hears only TDoAs between anchors enters from the robust constant-
        velocity fit of its newest `ENTRY_WINDOW_S` of TDoAs, thinned to `ENTRY_MAX_TDOAS`
        (most of them fit, chi-square, at a noise scale the fit estimates up to
        `tdoa.entry_max_scale`: TDoAs all noisier than declared would otherwise never fit),
        with the fit's covariance inflated as an aperture's is and its velocity of
        `init.vel_sigma_mps`; then those TDoAs and its heights go into the graph."""
        host, cfg = self.host, self.config.init
        anchors = host.builder.anchor_positions()
        newest = node.tdoas[-1][0]
        used = entry_rows([row for row in node.tdoas if row[0] >= newest - ENTRY_WINDOW_S])
        z = fixed_height(node)
        tdoa_model = MODELS["tdoa"]
        fix = solve_tdoa_position(
            np.array([anchors[r.a] for _, r in used]),
            np.array([anchors[r.b] for _, r in used]),
            np.array([r.tdoa for _, r in used]),
            np.array([host.gate.record_sigma(tdoa_model, r) for _, r in used]),
            z,
            np.array([t for t, _ in used]),
            self.config.tdoa.entry_max_scale,
        )
        st = host.status[node.node_id]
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
        host.builder.start_chain(
            node.node_id,
            t0,
            fix.world_p + (t0 - t_mid) * world_v,
            world_v,
            cov,
            cfg.vel_sigma_mps,
            host.motion_of(node.node_id),
        )
        # the few ranges it had go in too
        self._replaying = node.node_id
        try:
            host.replay(node, t0, [r for _, r in used] + [rec for *_, rec in node.ranges])
        finally:
            self._replaying = None
        host.now_tracking(node.node_id, now, "entered from its TDoAs")
        host.counts["nodes entered from TDoAs"] += 1
        return True
