"""The offline smoother: every measurement of a log in one graph, then estimates of every
node at every keyframe from all the data (past and future).

It shares the frontend and graph builder with the online tracker, which decide, causally, what
enters (iSAM2 over a window of `batch.causal_lag_s` gives them their estimates as they go,
every state kept with its value as it leaves; 0: iSAM2 over the whole history). Then the
whole graph is solved again by Levenberg-Marquardt with every interpolated range re-weighed
at the solution (`refine.py`), and the covariances are the marginals of that final solution
(`final_marginals.py`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from factors import asymmetric_huber_weight
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import (
    Estimate,
    Range,
    Record,
    mat3,
    record_time,
    vec3,
)
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.core.timebase import elapsed_reaches, nearest_index
from fgloc.estimator.backend import FullBackend, WindowedHistory, merged_values
from fgloc.estimator.bodies import BodyResult
from fgloc.estimator.chains import Chain, Keyframe, interval_prior, intervals_to_loosen
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.delta import AddedRange, AddResult, GraphDelta, Reweighable
from fgloc.estimator.final_marginals import FinalMarginals, picks
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.gate import GATE_CHI2_1DOF
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.policy import PluginFactory, PolicyFactory, advance
from fgloc.estimator.posegraph import PoseGraphResult
from fgloc.estimator.refine import end_at, refine
from fgloc.estimator.rounds import drive
from fgloc.estimator.wholegraphs import whole_graphs

ProgressFn = Callable[[int], object]
READMIT_ROUNDS = 3  # solves that may take back gated ranges


@dataclass
class BatchResult:
    estimates: list[Estimate]
    status: list[NodeStatus]
    counts: dict[str, int]
    solve_s: float = 0.0
    rounds: int = 0
    timing: dict[str, float] = field(default_factory=dict)
    residuals: list[RangeResidual] = field(default_factory=list)  # at the smoothed solution


class BatchSmoother:
    """Smooths a whole log; one main method, `smooth`."""

    def __init__(
        self,
        config: EstimatorConfig,
        policy: PolicyFactory = Frontend,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        """`plugins`: the systems' parts in the frontend's decisions (`policy.Plugin`; the
        batch factory, `fgloc.pipeline.loop.make_smoother`, gives every system's)."""
        config = config.without_nlos_mixture()  # the final solve re-weighs every range
        self.config = config
        self.builder = GraphBuilder(config)
        self.frontend = policy(config, self.builder, self._sigma_of, plugins)
        # ranges the gate dropped, for the final solve to judge again (None: not kept)
        self._gated: list[tuple[Range, float]] | None = [] if config.batch.refine_passes else None
        batch = config.batch
        self.backend: FullBackend | WindowedHistory = (
            WindowedHistory(
                batch.causal_lag_s,
                config.online.marginalize_every_s,
                batch.relinearize_threshold,
                batch.relinearize_skip,
            )
            if batch.causal_lag_s > 0
            else FullBackend(batch.relinearize_threshold, batch.relinearize_skip)
        )
        self._causal_cov: dict[str, list[tuple[float, np.ndarray]]] = {}  # node -> (t, 3x3)
        self._motion_index: dict[int, int] = {}  # keyframe's position key -> its prior's place
        self._sigma_at: dict[str, tuple[float, float]] = {}  # node -> (log time, sigma)
        self._now = -np.inf
        self._solved: dict[str, Keyframe] = {}  # node -> its newest solved keyframe
        self._posed: dict[str, NodeStatus] = {}  # nodes smoothed as pose graphs
        self._posed_estimates: list[Estimate] = []
        self._ranges: list[AddedRange] = []  # every range in the graph, for its residual
        self._graph = gtsam.NonlinearFactorGraph()  # every factor, for the final solve
        self._reweighable: list[Reweighable] = []  # index: place in self._graph
        self._turn_breaks: list[tuple[str, float, float]] = []  # detected turns' breaks
        self._final: gtsam.Values | None = None
        self._start = gtsam.Values()  # the final solve's start
        self._marginals: FinalMarginals | None = None  # of the final solution
        self._marginals_s = 0.0  # building them (the final solve's share of the time)

    def smooth(self, records: Sequence[Record], progress: ProgressFn | None = None) -> BatchResult:
        """All records, in any order: nodes that log odometry are smoothed as pose graphs
        (`posegraph.py`); the rest sorted by time, added round by round, then solved."""
        start = time.perf_counter()
        records, posed = self._pose_graphs(records)
        if progress is not None:
            progress(sum(r.status.measurements for r in posed))
        ordered = sorted(records, key=lambda r: (record_time(r) is not None, record_time(r) or 0))
        period = self.config.online.round_period_s
        now, last_solve = -np.inf, -np.inf

        def step(round_records: list[Record]) -> None:
            nonlocal now, last_solve
            times = [t for r in round_records if (t := record_time(r)) is not None]
            now = max([now, *times])
            if isinstance(self.backend, WindowedHistory):  # nothing attaches to what left
                cutoff = self.backend.cutoff(now)  # (the chains keep it: no prune)
                self.builder.window_start_t = max(self.builder.window_start_t, cutoff)
            events = advance(self.frontend, self.builder, round_records, now, None, None)
            self._turn_breaks += events.breaks
            if self._gated is not None:  # the final solve judges the gated ranges
                self._gated += events.gated
            if events.entered or elapsed_reaches(last_solve, now, self.config.batch.update_every_s):
                self._solve(now)
                last_solve = now

        n_rounds = 0
        for round_records, _, _ in drive(step, ordered, period):
            n_rounds += 1
            if progress is not None:
                progress(len(round_records))
        self.builder.flush_deferred(now, force_all=True)
        self._solve(now)
        self.backend.settle(self.config.batch.final_iterations)
        causal = time.perf_counter()
        self._refine(now)
        refined = time.perf_counter()
        estimates = self._estimates() + self._posed_estimates
        estimates.sort(key=lambda e: (e.t, e.id))
        done = time.perf_counter()
        timing = {
            "causal pass": causal - start,
            "final solve": refined - causal - self._marginals_s,
            "marginals": self._marginals_s + done - refined,
        }
        return BatchResult(
            estimates,
            self.status(),
            dict(self.frontend.counts),
            solve_s=done - start,
            rounds=n_rounds,
            timing=timing,
            residuals=self._final_residuals(),
        )

    def _final_residuals(self) -> list[RangeResidual]:
        """Every range at the smoothed solution, in time order, for the viewer: those in the
        graph with the NLOS-aware weight the final solve gave them ("nlos" for a long range
        it down-weighted, "downweighted" for a short one), and those the gate kept out
        ("outlier", weight 0)."""
        out = []
        for r, residual in self._solved_ranges(self._values()):
            weight = self._weight(residual, r.sigma_m)
            flag = "" if weight >= 1.0 else ("nlos" if residual > 0 else "downweighted")
            out.append(
                RangeResidual(r.t, r.a, r.b, r.range_m, residual, r.sigma_m, weight, flag=flag)
            )
        for rec, sigma in self._gated or []:
            if self._spans(rec.a, rec.t) and self._spans(rec.b, rec.t):
                ends = [self.builder.predict(n, rec.t) for n in (rec.a, rec.b)]
                residual = rec.range - float(np.linalg.norm(ends[0] - ends[1]))
                out.append(
                    RangeResidual(
                        rec.t, rec.a, rec.b, rec.range, residual, sigma, 0.0, flag="outlier"
                    )
                )
        out.sort(key=lambda r: r.t)
        return out

    def _solved_ranges(self, values: gtsam.Values) -> Iterator[tuple[AddedRange, float]]:
        """Every range in the graph whose ends `values` hold, in time order, with its
        residual there (m)."""
        for r in sorted(self._ranges, key=lambda r: r.t):
            ends = [end_at(e, values) for e in (r.end_a, r.end_b)]
            if ends[0] is not None and ends[1] is not None:
                yield r, r.range_m - float(np.linalg.norm(ends[0] - ends[1]))

    def _pose_graphs(
        self, records: Sequence[Record]
    ) -> tuple[list[Record], list[PoseGraphResult | BodyResult]]:
        """Rigid bodies and nodes with odometry, each smoothed whole (`wholegraphs.py`); the
        other records remain."""

        def status(node: NodeStatus, estimates: Sequence[Estimate]) -> None:
            self._posed[node.node_id] = node
            self._posed_estimates += estimates

        return whole_graphs(records, self.config, self.frontend.counts, self.frontend.warn, status)

    def status(self) -> list[NodeStatus]:
        return self.frontend.report() + list(self._posed.values())

    def counts(self) -> dict[str, int]:
        return dict(self.frontend.counts)

    def anchor_positions(self) -> dict[str, tuple[float, float, float]]:
        return {k: vec3(p) for k, p in self.builder.anchor_positions().items()}

    def warnings(self) -> list[str]:
        return self.frontend.warnings()

    def partial_estimates(self) -> list[Estimate]:
        """The estimates of the data smoothed so far, without covariances (an interrupted
        run's results: marginals of every keyframe would hold up the exit)."""
        partial = self._estimates(covariance=False) + self._posed_estimates
        return sorted(partial, key=lambda e: (e.t, e.id))

    def _refine(self, now: float) -> None:
        """The final solve of the whole graph (LM, ranges re-weighed); then the ranges the
        causal gate dropped are judged again at that solution, those that fit go in, and the
        graph is solved again; covariances are the marginals of the last solution."""
        if not self.config.batch.refine_passes or not self._graph.size():
            return
        self.builder.window_start_t = -np.inf  # the whole graph is solved now: all attach
        self._loosen_at_turns()
        self._start = self._start_values()
        self._final = self._solve_whole(self._start)
        for _ in range(READMIT_ROUNDS):  # each solution may explain more of the rest
            if not self._readmit_gated(now):
                break
            self._final = self._solve_whole(self._final)
        if self.config.batch.covariance:
            started = time.perf_counter()
            chains = [*self.builder.retired, *self.builder.chains.values()]
            biases = self.builder.biases.values()
            step, counts = self.config.batch.covariance_every_s, self.frontend.counts
            try:
                self._marginals = FinalMarginals(
                    self._graph, self._final, chains, biases, step, counts
                )
            except (RuntimeError, MemoryError):  # indeterminate, or too big: the causal pass's
                counts["marginals of the final solve unavailable"] += 1
            self._marginals_s = time.perf_counter() - started

    def _loosen_at_turns(self) -> None:
        """The motion priors at each detected turn's break get the turn's motion noise in
        the final solve's graph (as the online tracker does in its window)."""
        for node_id, t0, t1 in self._turn_breaks:
            chain = self.builder.chains.get(node_id)
            if chain is None:
                continue
            for kf in chain.keyframes:  # their places in the whole graph
                kf.motion_index = self._motion_index.get(kf.key_p, -1)
            for prev, kf, q in intervals_to_loosen(chain, t0, t1):
                kf.q_in = q
                self._graph.replace(kf.motion_index, interval_prior(prev, kf, chain.motion))
                self.frontend.counts["turns: motion priors loosened (final solve)"] += 1

    def final_graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The whole graph of the final solve (its factors with their final weights) and the
        start it was solved from (for a plain-GTSAM floor: `fgloc.bench.speed`)."""
        return self._graph, gtsam.Values(self._start)

    def _start_values(self) -> gtsam.Values:
        """The final solve's start: the causal pass's solution of every state; a state it
        never solved (left the window between two takes) starts at its keyframe's guess."""
        values = self.backend.all_values()
        for chain in [*self.builder.retired, *self.builder.chains.values()]:
            for kf in chain.keyframes:
                for key, guess in ((kf.key_p, kf.p), (kf.key_v, kf.v)):
                    if not values.exists(key):
                        values.insert(key, np.asarray(guess, float))
                        self.frontend.counts["final solve: a state started at its guess"] += 1
        return values

    def _weight(self, residual_m: float, sigma_m: float) -> float:
        """A range's robust weight at the smoothed solution (NLOS-aware: long ranges count less)."""
        cfg = self.config.range
        return asymmetric_huber_weight(residual_m, sigma_m, cfg.kernel_k, cfg.long_kernel_k)

    def _solve_whole(self, initial: gtsam.Values) -> gtsam.Values:
        refined = refine(
            self._graph, initial, self._reweighable, self._weight, self.config.batch.refine_passes
        )
        self._reweighable = refined.items
        self.frontend.counts["re-weighed: interpolated range (final solve)"] += refined.reweighed
        return refined.values

    def _readmit_gated(self, now: float) -> int:
        """Ranges the innovation gate dropped that the smoothed solution explains (the same
        chi-square bound, on the range's own sigma) go into the graph with their robust
        weight at that solution; returns how many (their new keyframes, if any, are added to
        `self._final`)."""
        gated, self._gated = self._gated or [], []
        still_out: list[tuple[Range, float]] = []
        if not gated:
            return 0
        assert self._final is not None
        keys = [
            k
            for c in self.builder.chains.values()
            for kf in c.keyframes
            for k in (kf.key_p, kf.key_v)
        ]
        self.builder.apply_estimates(
            {k: self._final.atPoint3(k) for k in keys if self._final.exists(k)}
        )
        admitted = 0
        for rec, sigma in gated:
            if not (self._spans(rec.a, rec.t) and self._spans(rec.b, rec.t)):
                continue  # a retired chain's, or one that would need a keyframe of its own
            distance = np.linalg.norm(
                self.builder.predict(rec.a, rec.t) - self.builder.predict(rec.b, rec.t)
            )
            residual = rec.range - float(distance)
            if residual**2 > GATE_CHI2_1DOF * sigma**2:
                still_out.append((rec, sigma))
                continue
            weight = self._weight(residual, sigma)
            result = self.builder.add_range(
                rec.t, rec.a, rec.b, rec.range, sigma, weight, kernel_sigma_m=sigma
            )
            admitted += int(result == AddResult.ADDED)
        self._gated = still_out
        self.builder.flush_deferred(now, force_all=True)
        self.frontend.counts["re-admitted: gated range fitting the smoothed solution"] += admitted
        delta = self._append(self.builder.take(now))
        self._final = merged_values(self._final, delta.values)
        return admitted

    def _spans(self, node_id: str, t: float) -> bool:
        """An anchor, or a node whose live chain has keyframes on both sides of `t`."""
        if node_id in self.builder.anchors:
            return True
        chain = self.builder.chains.get(node_id)
        return chain is not None and chain.keyframes[0].t <= t <= chain.newest.t

    def _append(self, delta: GraphDelta) -> GraphDelta:
        """Keep a delta's factors in the whole graph (for the final solve)."""
        self._ranges += delta.ranges
        base = self._graph.size()
        self._reweighable += [replace(item, index=base + item.slot) for item in delta.reweighable]
        for kf in delta.motion:  # (a windowed solver numbers its own graph's factors)
            self._motion_index[kf.key_p] = base + kf.motion_slot
        self._graph.push_back(delta.factors)
        return delta

    def _solve(self, now: float) -> None:
        delta = self._append(self.builder.take(now))
        if delta.factors.size() or delta.values.size():
            self.backend.update(delta)
        keys = [k for c in self.builder.chains.values() for k in (c.newest.key_p, c.newest.key_v)]
        self.builder.apply_estimates(self.backend.points(keys))
        self._solved = {n: c.newest for n, c in self.builder.chains.items()}
        self._now = now

    def _sigma_of(self, node_id: str) -> float:
        """Position sigma of a node's newest keyframe, for apertures and the range gate: a
        marginal costs milliseconds on the whole history, so one per node is reused for
        `covariance_every_s` of log time (as the reported covariances are)."""
        cached = self._sigma_at.get(node_id)
        stale = cached is None or elapsed_reaches(
            cached[0], self._now, self.config.batch.covariance_every_s
        )
        if stale and isinstance(self.backend, WindowedHistory):
            self._window_sigmas(self.backend)
            cached = self._sigma_at.get(node_id, (self._now, 0.0))
        elif stale and isinstance(self.backend, FullBackend):
            kf = self._solved.get(node_id)
            sigma = 0.0
            if kf is not None:
                cov = self.backend.covariance(kf.key_p)
                sigma = float(np.sqrt(cov[0, 0] + cov[1, 1]))
            self._sigma_at[node_id] = cached = (self._now, sigma)
        assert cached is not None
        return cached[1]

    def _window_sigmas(self, backend: WindowedHistory) -> None:
        """Every solved node's sigma whose marginal is `covariance_every_s` old, from one
        joint marginal of the window (one node's alone costs about as much as all of
        them); a node the window cannot give one keeps its last."""
        step = self.config.batch.covariance_every_s
        stale = {
            node: kf
            for node, kf in self._solved.items()
            if (c := self._sigma_at.get(node)) is None or elapsed_reaches(c[0], self._now, step)
        }
        found = backend.covariances(sorted(kf.key_p for kf in stale.values()))
        for node, kf in sorted(stale.items()):
            cov = found.get(kf.key_p)
            last = self._sigma_at.get(node, (self._now, 0.0))[1]
            sigma = float(np.sqrt(cov[0, 0] + cov[1, 1])) if cov is not None else last
            self._sigma_at[node] = (self._now, sigma)
            if cov is not None:  # the fallback of a final marginal that fails
                self._causal_cov.setdefault(node, []).append((kf.t, cov))

    def _values(self) -> gtsam.Values:
        return self._final if self._final is not None else self.backend.all_values()

    def _covariance(self, key: int) -> np.ndarray | None:
        """The final solution's marginal of keyframe `key`; when that failed, whole-history
        iSAM2's (the causal window's are the caller's: `_chain_covariances`); None when there
        is none."""
        if self._marginals is not None and (cov := self._marginals.covariance(key)) is not None:
            return cov
        if not isinstance(self.backend, FullBackend) or not self.backend.has(key):
            return None
        try:
            return self.backend.covariance(key)
        except RuntimeError:
            return None

    def _estimates(self, covariance: bool = True) -> list[Estimate]:
        values = self._values()
        chains: list[Chain] = [*self.builder.retired, *self.builder.chains.values()]
        correlation = self._residual_correlation(values) if covariance else None
        out = []
        for chain in chains:
            covs = self._chain_covariances(chain) if covariance else []
            for i, kf in enumerate(chain.keyframes):
                if not values.exists(kf.key_p):  # built, not yet solved (an interrupted run)
                    continue
                p, v = values.atPoint3(kf.key_p), values.atPoint3(kf.key_v)
                cov = covs[i] if covs else None
                if cov is not None and correlation is not None:
                    cov = correlation.variance_factor(chain.node_id) * cov
                out.append(
                    Estimate(
                        t=float(kf.t),
                        id=chain.node_id,
                        xyz=vec3(p),
                        cov=mat3(cov) if cov is not None else None,
                        vel=vec3(v),
                    )
                )
        out.sort(key=lambda e: (e.t, e.id))
        return out

    def _residual_correlation(self, values: gtsam.Values) -> ResidualCorrelation:
        """Every range's residual at the final solution, in time order, per link: how long
        its errors persist scales the nodes' covariances (see `correlation.py`)."""
        correlation = ResidualCorrelation(self.config.range.kernel_k)
        for r, residual in self._solved_ranges(values):
            correlation.observe(r.a, r.b, residual, r.sigma_m)
        return correlation

    def _chain_covariances(self, chain: Chain) -> list[np.ndarray | None]:
        """Marginals at keyframes `covariance_every_s` apart; every keyframe takes the
        nearest one (marginals cost milliseconds each; a two-hour log has 10^6 keyframes)."""
        if not self.config.batch.covariance or not chain.keyframes:
            return []
        picked = picks(chain, self.config.batch.covariance_every_s)
        covs = [self._covariance(kf.key_p) for kf in picked]
        missing = [i for i, cov in enumerate(covs) if cov is None]
        causal = self._causal_cov.get(chain.node_id)
        if missing and causal:  # the causal window's nearest in time (a filter's: larger)
            causal_t = np.array([t for t, _ in causal])
            at = nearest_index(causal_t, np.array([picked[i].t for i in missing]))
            for i, j in zip(missing, at, strict=True):
                covs[i] = causal[j][1]
        times = np.array([kf.t for kf in picked])
        return [covs[j] for j in nearest_index(times, np.array(chain.times))]
