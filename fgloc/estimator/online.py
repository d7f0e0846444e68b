"""The online tracker: one `update()` per ranging round, causal, with bounded memory.

Each update adds the round's measurements to a fixed-lag iSAM2 smoother and returns an
estimate of every tracked node: at the time it was last measured in this round, or coasted
to the round's time (marked `coasted`) when it was not measured but is still tracked.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from factors import RangeEnd, end_position, huber_weight, kernel_weight
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Record, mat3, record_time, vec3
from fgloc.core.results import NodeDiagnostics, NodeStatus, RangeResidual, RoundResult
from fgloc.core.timebase import elapsed_exceeds
from fgloc.estimator.backend import FixedLagBackend
from fgloc.estimator.bodytrack import BodyTracker
from fgloc.estimator.chains import Chain, ExternalState, Keyframe
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.delta import AddedRange, GraphDelta, Reweighable
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.policy import PluginFactory, PolicyFactory, advance
from fgloc.estimator.selfcheck import SelfCheck


class OnlineTracker:
    """Causal tracking of every node; one main method, `update`."""

    def __init__(
        self,
        config: EstimatorConfig,
        policy: PolicyFactory = Frontend,
        plugins: Sequence[PluginFactory] = (),
        bodies: bool = True,
    ) -> None:
        """`plugins`: the systems' parts in the frontend's decisions (`policy.Plugin`; the
        engine factory, `fgloc.pipeline.loop.make_tracker`, gives every system's). `bodies`:
        rigid bodies tracked as such (`bodytrack.py`); a shard of the decoupled engine does
        not (its tags are nodes)."""
        self.config = config
        self.builder = GraphBuilder(config)
        self.frontend = policy(config, self.builder, self._sigma_of, plugins)
        self.sigma_m: dict[str, float] = {}
        self._cov: dict[str, tuple[float, np.ndarray]] = {}  # node -> (time, 3x3)
        self._deferred_marginals = 0  # rounds in a row that left their marginals to the next
        self._cov_chain: dict[str, Chain] = {}  # the chain each node's marginal is of
        self._weighted: list[Reweighable] = []  # interpolated ranges in the window
        self.correlation = ResidualCorrelation(config.range.kernel_k)
        cfg = config.online
        self.backend = FixedLagBackend(
            cfg.lag_s, cfg.marginalize_every_s, cfg.relinearize_threshold, cfg.relinearize_skip
        )
        self.selfcheck = SelfCheck(config.selfcheck, config.init.aperture_s)
        self.now = -np.inf
        # an error common to this graph's nodes that it does not model (another graph's, as
        # the UAV's in a node shard: `decoupled.py`), added to every covariance reported
        self.persistent_cov = np.zeros((3, 3))
        self.bodies = BodyTracker(config) if bodies else None

    def update(self, records: Sequence[Record], now: float | None = None) -> RoundResult:
        """Add one round of records (in arrival order) and return the round's estimates.
        `now`: the round's time when this graph is one of several (its own records may be
        none: its nodes still coast and leave)."""
        start = time.perf_counter()
        times = [t for r in records if (t := record_time(r)) is not None]
        times += [now] if now is not None else []
        if times:
            self.now = max(self.now, max(times))
        if self.bodies is not None:
            records = self.bodies.take(records)
        self._self_check()
        # a gap longer than the window marginalises every keyframe: none is attached to
        events = advance(
            self.frontend,
            self.builder,
            records,
            self.now,
            self.config.init.solves_per_round,
            self.backend.cutoff(self.now),
        )
        turned = self._loosen_at(events.breaks)
        delta = self.builder.take(self.now)
        if delta.factors.size() or delta.values.size():
            self._update(delta)
        else:
            self.backend.idle()
        estimates, residuals = self._read_out(delta.new_keyframes, delta.ranges)
        residuals += events.outliers
        if self.config.selfcheck.enabled:
            self.selfcheck.keep(records, self._own)
            self.selfcheck.observe(residuals, lambda n: n in self.builder.chains)
        diagnostics = self._diagnostics([e.id for e in estimates], turned)
        if self.bodies is not None:
            estimates += self.bodies.update()
        self.builder.prune(self.backend.cutoff(self.now))
        self._reweigh()
        return RoundResult(
            self.now,
            estimates,
            residuals,
            time.perf_counter() - start,
            events.entered,
            events.lost,
            diagnostics,
        )

    def _self_check(self) -> None:
        """The node most inconsistent with its ranges, if any fails the self-check, re-enters
        from its recent ranges (`fgloc.estimator.selfcheck`), before this round's records."""
        if not self.config.selfcheck.enabled:
            return
        chains = self.builder.chains
        found = self.selfcheck.inconsistent(self.now, self.frontend.tracking_since, list(chains))
        if found is None:
            return
        self.frontend.reenter(found, self.selfcheck.recent(found.node_id))
        self.selfcheck.forget(found.node_id)
        self.selfcheck.events.append((found.node_id, found.t))

    def _own(self, node_id: str) -> bool:
        """A node this graph estimates: not an anchor, nor another graph's node."""
        return node_id not in self.builder.anchors and node_id not in self.builder.externals

    def _loosen_at(self, breaks: list[tuple[str, float, float]]) -> set[str]:
        """Turns the plug-ins detected this round: the motion priors at each break are
        loosened (see `GraphBuilder.loosen_motion`), clear of the window's edge. Returns
        the nodes that turned."""
        edge = self.backend.cutoff(self.now) + self.config.online.marginalize_every_s
        for node_id, t0, t1 in breaks:
            if self.builder.loosen_motion(node_id, t0, t1, edge, self.backend.holds_on):
                self.frontend.counts["turns: motion priors loosened at the break"] += 1
        return {node_id for node_id, _, _ in breaks}

    def _diagnostics(self, nodes: list[str], turned: set[str]) -> dict[str, NodeDiagnostics]:
        """Each reported node's motion noise, turn state and time since it was last measured."""
        out = {}
        for node_id in nodes:
            chain = self.builder.chains[node_id]
            q = chain.newest.q_in
            last = self.frontend.last_measured.get(node_id, self.now)
            out[node_id] = NodeDiagnostics(
                motion_q_xy=float(q[0]) if q is not None else 0.0,
                turning=node_id in turned or self.now <= chain.turn_until,
                since_measured_s=max(0.0, self.now - last),
            )
        return out

    def _update(self, delta: GraphDelta) -> None:
        rebuilds = self.backend.rebuilds
        self.backend.update(delta)
        if self.backend.rebuilds != rebuilds:  # a rebuilt window: every index is new
            self._weighted = []
            for chain in self.builder.chains.values():
                for kf in chain.keyframes:
                    kf.motion_index = -1
        self._weighted += [r for r in delta.reweighable if r.index >= 0]

    def _reweigh(self) -> None:
        """Iteratively reweighted least squares over the window, for the interpolated ranges
        (their factors cannot carry a kernel; with `nlos.enabled` every range, weighed by the
        NLOS mixture, `fgloc.estimator.nlos`): each one's Huber weight is taken again from its
        residual at the current estimate, on the kernel width it arrived with (the sigma of
        its innovation: a width on the bare range sigma shunned good ranges and cost 20 %
        of accuracy on a seed), and its factor replaced when the weight has moved
        by more than a factor of two (a weight frozen on arrival would keep an outlier that
        came before the node was well known, or shun a good range that came during a turn)."""
        # a factor on keyframes about to be marginalised goes with them, and iSAM2 reuses its
        # slot: only those clear of the window's edge are weighed again
        edge = self.backend.cutoff(self.now) + self.config.online.marginalize_every_s
        live = [
            r
            for r in self._weighted
            if min(r.t - r.end_a.dt_s, r.t - r.end_b.dt_s) >= edge and self.backend.holds(r.index)
        ]
        self._weighted = live
        if not live:
            return
        values = self.backend.points(
            sorted({k for r in live for e in (r.end_a, r.end_b) for k in e.keys})
        )
        distances = _distances_at([(r.end_a, r.end_b) for r in live], values)
        kept = []
        residuals = np.array([r.range_m for r in live]) - np.array(distances)
        nlos = self.builder.nlos
        offsets, sigmas = np.zeros(len(live)), np.array([r.sigma_m for r in live])
        if nlos is not None:
            links, times = [r.link for r in live], np.array([r.t for r in live])
            # at the estimate a line-of-sight range's residual is of its own sigma (the
            # innovation's, wider, let NLOS excess pass as noise: 0.75 -> 0.36 m static
            # on nlos-iid, typical seed 11)
            excess, cfg = self.builder.excess, nlos.config
            if excess is not None:  # each link's persistent excess beside the mixture
                # what the ends' own uncertainty puts on the predicted distance, common to a
                # link's ranges in the window: that much of its mean residual is theirs
                ends = cfg.excess_ends
                spread = [
                    0.5 * (self._sigma_of(a) ** 2 + self._sigma_of(b) ** 2) if ends else 0.0
                    for a, b in links
                ]
                weights, offsets, sigmas = excess.weigh(
                    links,
                    times,
                    residuals,
                    sigmas,
                    np.array(spread),
                    nlos.link_shares(links, times),
                    nlos.mean_excess_m,
                    cfg.outlier_share,
                    cfg.outlier_width_m,
                )
                weights = np.maximum(weights, cfg.min_weight)
            else:
                weights = nlos.weights(links, times, residuals, sigmas)
        else:
            weights = np.array(
                [
                    huber_weight(res, r.kernel_sigma_m, self.config.range.kernel_k)
                    for res, r in zip(residuals, live, strict=True)
                ]
            )
        for item, weight, offset, sigma in zip(
            live, weights.tolist(), offsets.tolist(), sigmas.tolist(), strict=True
        ):
            moved = abs(offset - item.offset_m) > OFFSET_MOVES * item.sigma_m
            ratio = REWEIGH_RATIO * weight < item.weight or weight > REWEIGH_RATIO * item.weight
            if moved or ratio:
                self.builder.reweigh(item, weight, offset, sigma)
                self.frontend.counts[
                    "re-weighed: range (NLOS mixture)" if nlos else "re-weighed: interpolated range"
                ] += 1
            else:
                kept.append(item)
        self._weighted = kept

    def _sigma_of(self, node_id: str) -> float:
        """The horizontal position sigma of a node at its last marginal (m); of another
        graph's node, at its newest state here."""
        if node_id in self.builder.externals and node_id not in self.builder.chains:
            return float(np.sqrt(2.0 * self.builder.externals.var_h(node_id, self.now)))
        return self.sigma_m.get(node_id, 0.0)

    def state_at(self, node_id: str, t: float) -> ExternalState | None:
        """A tracked node's state at `t` as another graph takes it: its keyframe at or before
        `t` moved on by its velocity, and that keyframe's marginal grown by the motion noise;
        None if the node is not tracked or has no marginal yet."""
        chain = self.builder.chains.get(node_id)
        if chain is None or node_id not in self._cov:
            return None
        kf = chain.keyframes[max(chain.index_at_or_before(t), 0)]
        cov = self._covariance_at(node_id, kf, t)
        assert cov is not None
        q = chain.motion.q(float(np.linalg.norm(kf.v[:2])), False)
        return ExternalState(node_id, t, kf.p + (t - kf.t) * kf.v, kf.v.copy(), cov, q)

    def states(self) -> dict[str, ExternalState]:
        """Every tracked node with a marginal, at its newest keyframe (for other graphs)."""
        states = {n: self.state_at(n, chain.newest.t) for n, chain in self.builder.chains.items()}
        return {n: s for n, s in states.items() if s is not None}

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return self.builder.anchor_positions()

    def counts(self) -> dict[str, int]:
        counts = dict(self.frontend.counts)
        if self.bodies is not None:
            counts.update(self.bodies.counts)
        if failed := self.backend.failed_marginals:
            counts["unreported: marginal of an indeterminate system (last one kept)"] = failed
        return counts

    def status(self) -> list[NodeStatus]:
        return self.frontend.report() + (self.bodies.status() if self.bodies is not None else [])

    def warnings(self) -> list[str]:
        return self.frontend.warnings()

    def _read_out(
        self, new_keyframes: dict[str, list[Keyframe]], ranges: list[AddedRange]
    ) -> tuple[list[Estimate], list[RangeResidual]]:
        chains = self.builder.chains
        keys = [k for c in chains.values() for k in (c.newest.key_p, c.newest.key_v)]
        keys += [k for r in ranges for e in (r.end_a, r.end_b) for k in e.keys]
        solved = self.backend.points(sorted(set(keys)))
        self.builder.apply_estimates(solved)
        reported = [
            node_id
            for node_id in chains
            if node_id in new_keyframes
            or not elapsed_exceeds(
                self.frontend.last_measured.get(node_id, self.now),
                self.now,
                self.config.online.coast_s,
            )
        ]
        # the gates and entry need the nodes' sigmas even when covariances are not reported:
        # without them an uncertain node would pass as exact (fewer marginals per round then)
        self._refresh_covariances(
            reported,
            self.config.online.covariances_per_round if self.config.online.covariance else 1,
        )
        estimates = [self._estimate(n, chains[n].newest, n not in new_keyframes) for n in reported]
        residuals = [self._residual(r, solved) for r in ranges]
        for res in residuals:
            self.correlation.observe(res.a, res.b, res.residual_m, res.sigma_m)
        return estimates, residuals

    def _refresh_covariances(self, nodes: list[str], budget: int) -> None:
        """Marginals of the `budget` stalest nodes' newest keyframes (bounded time per round),
        of those measured this round: their keyframes sit at the top of the tree, where a
        marginal is cheap; the others are propagated until they are measured again.

        After an update that re-eliminated most of the tree (marginalisation, once a second)
        iSAM2's first marginal rebuilds its shortcuts to the root, 15-35 ms on the nine-node
        testbed; one round later the tree's top is fresh and a marginal costs under 1 ms
        again. So such a round (at most two in a row) reports the last marginals grown by the
        motion noise, and refreshes only the nodes that have none yet (all at once,
        `joint_covariances`)."""
        chains = self.builder.chains
        if self.backend.tree_rebuilt and self._deferred_marginals < MAX_DEFERRED_ROUNDS:
            self._deferred_marginals += 1
            fresh = [n for n in nodes if self._unknown_covariance(n)]
            covs = self.backend.joint_covariances([chains[n].newest.key_p for n in fresh])
            self._keep_covariances(fresh, covs)
            return
        self._deferred_marginals = 0
        stale = sorted(
            nodes, key=lambda n: -np.inf if self._unknown_covariance(n) else self._cov[n][0]
        )
        near_root = self.backend.near_root
        pick = [
            n for n in stale if self._unknown_covariance(n) or chains[n].newest.key_p in near_root
        ][:budget]
        self._keep_covariances(
            pick, self.backend.covariances([chains[n].newest.key_p for n in pick])
        )

    def _unknown_covariance(self, node_id: str) -> bool:
        """No marginal of the node's current chain (it has just (re-)entered the graph)."""
        return self._cov_chain.get(node_id) is not self.builder.chains.get(node_id)

    def _keep_covariances(self, nodes: list[str], covs: dict[int, np.ndarray]) -> None:
        for n in nodes:
            kf = self.builder.chains[n].newest
            if kf.key_p not in covs:  # its marginal was indeterminate (counted by the backend)
                continue
            self._cov[n] = (kf.t, covs[kf.key_p])
            self._cov_chain[n] = self.builder.chains[n]
            self.sigma_m[n] = float(np.sqrt(covs[kf.key_p][0, 0] + covs[kf.key_p][1, 1]))

    def _covariance_at(self, node_id: str, kf: Keyframe, t: float) -> np.ndarray | None:
        """The node's last marginal, grown by the motion noise up to `t` when it is older."""
        if node_id not in self._cov:
            return None
        t_cov, graph_cov = self._cov[node_id]
        cov = self.correlation.variance_factor(node_id) * graph_cov  # errors that persist
        cov = cov + self.persistent_cov
        if t <= t_cov:
            return cov
        q = self.builder.chains[node_id].motion.q(float(np.linalg.norm(kf.v[:2])), False)
        return cov + np.diag(q) * (t - t_cov) ** 3 / 3.0  # the motion prior's position block

    def _estimate(self, node_id: str, kf: Keyframe, coasted: bool) -> Estimate:
        t, p = kf.t, kf.p
        if coasted and self.now > kf.t:
            t, p = self.now, kf.p + (self.now - kf.t) * kf.v
        cov = self._covariance_at(node_id, kf, t) if self.config.online.covariance else None
        return Estimate(
            t=float(t),
            id=node_id,
            xyz=vec3(p),
            cov=mat3(cov) if cov is not None else None,
            vel=vec3(kf.v),
            extra=({"coasted": True} if coasted else {}) | self.frontend.geometry(node_id, p),
        )

    def _residual(self, r: AddedRange, solved: dict[int, np.ndarray]) -> RangeResidual:
        distance = _distance_at(r.end_a, r.end_b, solved)
        assert distance is not None  # `solved` holds every key of this round's ranges
        residual = r.range_m - distance
        cfg = self.config.range
        # the weight its factor applies at this solution: its kernel's, or the one an
        # interpolated factor was built with
        weight = (
            r.weight
            if r.interpolated
            else kernel_weight(cfg.kernel, residual, r.sigma_m, cfg.kernel_k)
        )
        return RangeResidual(
            r.t,
            r.a,
            r.b,
            r.range_m,
            residual,
            r.sigma_m,
            weight,
            r.innovation_m,
            r.innovation_sigma_m,
            _flag(weight, residual),
        )


def _flag(weight: float, residual_m: float) -> str:
    """What the robust weight says of a range in the graph: nothing (full weight), a long
    range down-weighted ("nlos": NLOS only ever lengthens a range), or a short one."""
    if weight >= 1.0:
        return ""
    return "nlos" if residual_m > 0 else "downweighted"


MAX_DEFERRED_ROUNDS = 2  # relinearisation and marginalisation can re-order the tree in a row
REWEIGH_RATIO = 2.0  # a weight this many times off its factor's is worth a new factor
OFFSET_MOVES = 0.25  # ... and an offset moved by this many of its sigmas


def _distances_at(
    ends: list[tuple[RangeEnd, RangeEnd]], world_points: dict[int, np.ndarray]
) -> list[float]:
    """The distance between each pair of ends at their ranges' times (every key solved)."""

    def stack(side: int) -> np.ndarray:
        rows = [end_position(pair[side], world_points) for pair in ends]
        assert all(r is not None for r in rows)
        return np.array(rows, dtype=float).reshape(-1, 3)

    return [float(d) for d in np.linalg.norm(stack(0) - stack(1), axis=1)]


def _distance_at(
    end_a: RangeEnd, end_b: RangeEnd, world_points: dict[int, np.ndarray]
) -> float | None:
    p_a, p_b = end_position(end_a, world_points), end_position(end_b, world_points)
    return None if p_a is None or p_b is None else float(np.linalg.norm(p_a - p_b))
