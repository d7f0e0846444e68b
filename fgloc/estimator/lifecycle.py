"""A node's life in the graph: it enters when it can be localised (from a synthetic aperture
of ranges to nodes already known, by the location-velocity solver, or as a plug-in lets it:
PnPLoc's TDoA-only entry), and it leaves when silent too long.

Until it enters, a node's ranges are buffered (`pending.PendingNode`) and its status says
why it waits. Entry is decided by the fit's information alone (its ranges agree, its
covariance is within the range model's linear reach, no second solution fits nearly as
well), after the plug-ins chose among the fits (TrackIO's mirror hypotheses). Entry costs a
solve, so a round tries a bounded number of nodes, the best-determined first when many wait.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.geometry import anchor_geometry, canonical, fmt_vec
from fgloc.estimator.initialize import (
    MAX_INDOOR_SPEED_MPS,
    Aperture,
    LvSolution,
    solve_lv,
    static_or_moving,
)
from fgloc.estimator.pending import (
    PendingNode,
    end_sigmas,
    entry_prior,
    entry_priority,
    fixed_height,
    node_other_ends,
    with_inherited_error,
)
from fgloc.estimator.policy import EntryChoice, Host

MIN_APERTURE_RANGES = 4  # the fewest with a residual degree of freedom for a 3-D point
MANY_PENDING = 100  # this many nodes waiting to enter is warned about (junk IDs?)
PUT_OFF = "entry attempts put off (init.solves_per_round)"
# a smoother (no budget) solves at most this many entries a round once more nodes wait than
# one a round would reach: thousands of junk IDs worth a solve each cost bounded time
OVERLOADED_SOLVES = 1
VERTICAL_COS = 0.9
# a node back after a silence is elsewhere beyond this many sigmas of its entry fit, with a
# floor (m) in quadrature for what a node standing still still moves (a step, a turn)
RETURN_SIGMAS, RETURN_FLOOR_M = (
    4.0,
    1.0,
)  # a weakest direction within 26 degrees of vertical is a height


class Lifecycle:
    """Pending nodes entering the graph, tracked nodes leaving it."""

    def __init__(self, host: Host) -> None:
        self.host = host
        # the host's own (shared, never rebound)
        self.config, self.builder, self.status = host.config, host.builder, host.status
        self.pending, self.counts, self.fixed_nodes = host.pending, host.counts, host.fixed_nodes
        self.last_measured = host.last_measured
        # node -> (when, where) its chain was when it was dropped silent: its return is
        # compared with it (`_back_elsewhere`)
        self.left_at: dict[str, tuple[float, np.ndarray]] = {}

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
            for plugin in self.host.plugins:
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
        for plugin in self.host.plugins:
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
        if node.node_id in self.fixed_nodes:
            return solve_lv(ap, t_mid, z_fixed=z_fixed, static=True)
        still, moving, moves = static_or_moving(ap, t_mid, z_fixed, self.config.init)
        return moving if moves else still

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
        self._back_elsewhere(node.node_id, sol, now)
        self._enter(node, sol)
        reason = "entered from a synthetic aperture"
        if st.undetermined is not None:
            reason += f" (height undetermined: sigma {sigma_m:.1f} m)"
        self.host.now_tracking(node.node_id, now, reason)
        st.undetermined, st.undetermined_sigma_m = undetermined
        self.counts["nodes entered from an aperture"] += 1
        return True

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
            self.host.motion_of(node.node_id),
        )
        self.host.replay(node, t0, [rec for *_, rec in node.ranges])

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

    def _back_elsewhere(self, node_id: str, sol: LvSolution, now: float) -> None:
        """A node dropped when it went silent that enters again: where it comes back is
        compared with where it left. Beyond what the fit and a still node's doubt explain
        (`RETURN_SIGMAS` of the fit's sigma and `RETURN_FLOOR_M` in quadrature), it moved
        while silent: reported (`checks.reentry`: how far, after how long), counted."""
        left = self.left_at.pop(node_id, None)
        if left is None:
            return
        t_left, world_p = left
        moved_m = float(np.linalg.norm(sol.world_p[:2] - world_p[:2]))
        if moved_m <= RETURN_SIGMAS * float(np.hypot(sol.sigma_p_m, RETURN_FLOOR_M)):
            return
        st = self.status[node_id]
        count = int(st.checks.get("reentry", {}).get("count", 0)) + 1  # type: ignore[call-overload]
        st.checks["reentry"] = {
            "t": round(now, 3),
            "count": count,
            "moved_m": round(moved_m, 2),
            "silent_s": round(now - t_left, 1),
            "reason": (
                f"back {moved_m:.1f} m from where it was last tracked, after {now - t_left:.0f} s "
                f"unheard: it moved while silent (re-entered from its new ranges)"
            ),
        }
        self.counts["nodes back elsewhere after a silence"] += 1

    def _retire(self, node_id: str, reason: str) -> str:
        chain = self.builder.chains[node_id]
        self.left_at[node_id] = (self.last_measured.get(node_id, chain.newest.t), chain.newest.p)
        self.builder.drop_chain(node_id)
        for plugin in self.host.plugins:
            plugin.retire(node_id)
        st = self.status[node_id]
        st.state, st.reason = "lost", reason
        return node_id

    def many_pending(self) -> list[str]:
        if len(self.pending) < MANY_PENDING:
            return []
        put_off = self.counts[PUT_OFF]
        return [
            f"{len(self.pending):,} nodes pending: heard, not localisable yet (unknown or "
            f"corrupt IDs?); {put_off:,} entry attempts put off by the per-round budget, the "
            "best-determined nodes tried first"
        ]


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
