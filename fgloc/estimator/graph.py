"""Builds the factor graph from measurements, for both the online tracker and the batch smoother.

Every node that is not an anchor is a chain of keyframes, each a position and a velocity at
one time, joined by constant-velocity motion priors (white-noise acceleration). A measurement
opens a keyframe at exactly its own time, so its factor is native, unless the node's newest
keyframe is closer than `min_keyframe_dt_s` (very close keyframes make the system stiff).
Such a measurement, and one arriving late between two keyframes, enters the graph through
GTSAM's native GP interpolation between the two keyframes around it; one that falls after the
newest keyframe waits until the next keyframe exists. Under constant velocity the
interpolation is exactly TrackIO's eq. (3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import gtsam
import numpy as np

from factors.registry import MODELS, MeasurementModel
from fgloc.core.config import EstimatorConfig
from fgloc.core.keys import KeyAllocator
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches
from fgloc.estimator.attach import Located, Where, interpolated, psd, range_end
from fgloc.estimator.biases import FixBiases
from fgloc.estimator.chains import (
    SAME_TIME_S,
    Chain,
    ExternalState,
    ExternalStates,
    Keyframe,
    MotionModel,
    interval_prior,
    intervals_to_loosen,
)
from fgloc.estimator.delta import AddedRange, AddResult, Deferred, GraphDelta, Reweighable
from fgloc.estimator.linkexcess import LinkExcess
from fgloc.estimator.nlos import NlosMixture

MIN_FORCED_DT_S = 0.02  # a forced keyframe closer than this shares its neighbour's time


class GraphBuilder:
    """Turns measurements into factors and initial values, and keeps each node's keyframes."""

    def __init__(self, config: EstimatorConfig, keys: KeyAllocator | None = None) -> None:
        self.config = config
        self.keys = keys or KeyAllocator()
        self.anchors: dict[str, tuple[int, np.ndarray]] = {}
        self.externals = ExternalStates()
        self.chains: dict[str, Chain] = {}
        self.retired: list[Chain] = []
        self.fix_biases = FixBiases(config.fix, self.keys)
        self.nlos = NlosMixture(config.nlos) if config.nlos.enabled else None  # range weights
        self.excess = LinkExcess(config.nlos) if self.nlos and config.nlos.link_excess else None
        self.biases = self.fix_biases.chains  # node -> its fixes' bias states
        self.deferred: list[Deferred] = []
        self._by_key: dict[int, Keyframe] = {}
        self.delta = GraphDelta()
        self._interp_counter = 0
        self._attached: list[int] = []  # the keys the last attached factor is on
        self._compose_last: Callable[
            [Callable[[list[int], bool], gtsam.NonlinearFactor]], gtsam.NonlinearFactor
        ] = lambda make: make([], False)
        # keyframes older than this are being marginalised by a windowed solver: nothing new
        # attaches to them (each chain's newest keyframe still links to the next one)
        self.window_start_t = -np.inf

    # -- nodes -------------------------------------------------------------------------------

    def add_anchor(self, node_id: str, world_p: np.ndarray, sigma_m: float | None) -> int:
        """Add a surveyed anchor (once); returns its key."""
        if node_id in self.anchors:
            return self.anchors[node_id][0]
        key = self.keys.anchor(node_id)
        sigma = sigma_m if sigma_m else self.config.anchor.exact_sigma_m
        noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        self.delta.factors.add(gtsam.PriorFactorPoint3(key, world_p, noise))
        self.delta.values.insert(key, world_p)
        self.anchors[node_id] = (key, np.asarray(world_p, dtype=float))
        return key

    def start_chain(
        self,
        node_id: str,
        t: float,
        world_p: np.ndarray,
        world_v: np.ndarray,
        cov_p: np.ndarray,
        sigma_v_mps: float,
        motion: MotionModel,
    ) -> Keyframe:
        """Open a node's chain with its first keyframe and a Gaussian prior on it."""
        chain = Chain(node_id, motion)
        self.chains[node_id] = chain
        kf = self._new_keyframe(chain, t, world_p, world_v)
        self.delta.factors.add(
            gtsam.PriorFactorPoint3(kf.key_p, world_p, gtsam.noiseModel.Gaussian.Covariance(cov_p))
        )
        self.delta.factors.add(
            gtsam.PriorFactorPoint3(
                kf.key_v, world_v, gtsam.noiseModel.Isotropic.Sigma(3, sigma_v_mps)
            )
        )
        return kf

    def drop_chain(self, node_id: str) -> None:
        """Forget a node's chain (it left); its keys stay in the solver until marginalised."""
        chain = self.chains.pop(node_id, None)
        if chain is not None:
            self.retired.append(chain)
        self.deferred = [d for d in self.deferred if node_id not in d.nodes]

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return {node_id: p for node_id, (_, p) in self.anchors.items()}

    def has(self, node_id: str) -> bool:
        return node_id in self.anchors or node_id in self.chains or node_id in self.externals

    def predict(self, node_id: str, t: float) -> np.ndarray:
        if node_id in self.anchors:
            return self.anchors[node_id][1]
        if node_id in self.chains:
            return self.chains[node_id].predict(t)[0]
        return self.externals.nearest(node_id, t).at(t)

    # -- measurements ------------------------------------------------------------------------

    def add_range(
        self,
        t: float,
        a: str,
        b: str,
        range_m: float,
        sigma_m: float,
        weight: float = 1.0,
        kernel_sigma_m: float | None = None,
        innovation_m: float | None = None,
        offset_m: float = 0.0,
    ) -> AddResult:
        """Add one range between two known nodes. `weight` (0..1] is the robust weight the
        caller gave it from its innovation (`innovation_m`, of sigma `kernel_sigma_m`), used
        where the factor cannot carry a kernel; such a factor is listed in the delta's
        `reweighable`, to be weighed again later. `offset_m` (its link's excess) is taken
        off the range in its factor."""
        end_a, end_b = self._locate(a, t), self._locate(b, t)
        model, z = MODELS["range"], np.array([range_m - offset_m])
        result = self._attach((a, b), (end_a, end_b), self._inner(model, z, sigma_m, weight), t)
        if result == AddResult.DEFERRED:
            self.deferred.append(
                Deferred(
                    t,
                    (a, b),
                    lambda t_: self.add_range(
                        t_, a, b, range_m, sigma_m, weight, kernel_sigma_m, innovation_m, offset_m
                    ),
                )
            )
        elif result == AddResult.ADDED:
            ra, rb = range_end(end_a, self._attached[0]), range_end(end_b, self._attached[1])
            self.delta.ranges.append(
                AddedRange(t, a, b, range_m, sigma_m, ra, rb, weight, innovation_m, kernel_sigma_m)
            )
            if Where.BETWEEN in (end_a.where, end_b.where) or self.nlos is not None:
                compose = self._compose_last
                kernel = kernel_sigma_m if kernel_sigma_m is not None else sigma_m

                def build(w: float, off: float, sig: float) -> gtsam.NonlinearFactor:
                    return compose(self._inner(model, np.array([range_m - off]), sig, w))

                slot = self.delta.factors.size() - 1
                fields = (t, range_m, sigma_m, kernel, weight, ra, rb, (a, b), build, slot)
                self.delta.reweighable.append(Reweighable(*fields, offset_m=offset_m))
        return result

    def loosen_motion(
        self,
        node_id: str,
        t0: float,
        t1: float,
        edge_t: float,
        holds: Callable[[int, tuple[int, ...]], bool] = lambda index, keys: True,
    ) -> int:
        """A turn between `t0` and `t1`: the motion priors of the node's intervals that
        overlap it are replaced by ones with the turn's motion noise, so the velocity may
        change there (the aperture is cut at the turn, not only after it was detected).
        Only intervals already in the solver and starting after `edge_t` (clear of the
        window's edge), whose factor `holds(index, keys)` confirms is still there, are
        replaced; returns how many."""
        chain = self.chains.get(node_id)
        if chain is None:
            return 0
        loosened = [
            (prev, kf, q)
            for prev, kf, q in intervals_to_loosen(chain, t0, t1, edge_t)
            if holds(kf.motion_index, (prev.key_p, prev.key_v, kf.key_p, kf.key_v))
        ]
        for prev, kf, q in loosened:
            self.delta.removals.append(kf.motion_index)
            kf.q_in = q
            self._add_motion_prior(prev, kf, chain)
        return len(loosened)

    def reweigh(
        self, item: Reweighable, weight: float, offset_m: float = 0.0, sigma_m: float = 0.0
    ) -> None:
        """Replace a range's factor by one with a new robust weight, `offset_m` taken off it
        and sigma `sigma_m` (0: its own)."""
        self.delta.removals.append(item.index)
        self.delta.factors.add(item.build(weight, offset_m, sigma_m or item.sigma_m))
        self.delta.reweighable.append(
            replace(
                item, weight=weight, slot=self.delta.factors.size() - 1, index=-1, offset_m=offset_m
            )
        )

    def add_fix(self, t: float, node_id: str, world_z: np.ndarray, sigma: np.ndarray) -> AddResult:
        """An absolute fix: through the node's bias state when modelled (the fix then carries
        only its white noise), else with its whole sigma."""
        end = self._locate(node_id, t)
        sigma = np.broadcast_to(sigma, (3,)).astype(float)
        cfg = self.config.fix
        key_b = self.fix_biases.key(node_id, t, sigma, self.delta) if cfg.bias else None

        def inner(keys: list[int], interpolated: bool) -> gtsam.NonlinearFactor:
            if key_b is not None:
                white = gtsam.noiseModel.Isotropic.Sigma(3, cfg.white_sigma_m)
                # error (p - b) - z: the bias state b holds minus the fix's wandering error
                return gtsam.BetweenFactorPoint3(key_b, keys[0], world_z, white)
            return gtsam.PriorFactorPoint3(
                keys[0], world_z, gtsam.noiseModel.Diagonal.Sigmas(sigma)
            )

        return self._attach_or_defer(
            (node_id,), (end,), inner, t, lambda t_: self.add_fix(t_, node_id, world_z, sigma)
        )

    def add_altitude(self, t: float, node_id: str, z_m: float, sigma_m: float) -> AddResult:
        return self.add_measurement(MODELS["altitude"], t, (node_id,), np.array([z_m]), sigma_m)

    def add_measurement(
        self,
        model: MeasurementModel,
        t: float,
        nodes: tuple[str, ...],
        measured: np.ndarray,
        sigma_m: float,
        weight: float = 1.0,
    ) -> AddResult:
        """Any registered measurement between known nodes (`factors/registry.py`): its ends
        located at `t` (interpolated between keyframes where they fall between), its factor
        built by the model. `weight` as in `add_range`."""
        ends = tuple(self._locate(n, t) for n in nodes)
        return self._attach_or_defer(
            nodes,
            ends,
            self._inner(model, measured, sigma_m, weight),
            t,
            lambda t_: self.add_measurement(model, t_, nodes, measured, sigma_m, weight),
        )

    def _inner(
        self, model: MeasurementModel, measured: np.ndarray, sigma_m: float, weight: float
    ) -> Callable[[list[int], bool], gtsam.NonlinearFactor]:
        """The model's factor on the ends' keys: with the configured robust kernel, or, inside
        an interpolation (GTSAM 4.3's take no kernel), with its sigma widened by the weight."""
        cfg = self.config.range

        def inner(keys: list[int], interpolated: bool) -> gtsam.NonlinearFactor:
            if interpolated or self.nlos is not None:  # the weight in the sigma
                kernel = None if interpolated else (cfg.kernel, cfg.kernel_k)
                return model.build(keys, measured, sigma_m / np.sqrt(weight), kernel)
            return model.build(keys, measured, sigma_m, (cfg.kernel, cfg.kernel_k))

        return inner

    def flush_deferred(self, now: float, force_all: bool = False) -> dict[AddResult, int]:
        """Retry waiting measurements; those waiting longer than `defer_max_s` (or all, at the
        end of a log) get a keyframe of their own."""
        waiting, self.deferred = self.deferred, []
        counts = {r: 0 for r in AddResult}
        for item in waiting:
            result = item.add(item.t)
            if result == AddResult.DEFERRED:
                self.deferred.pop()  # `add` queued it again
                if force_all or elapsed_exceeds(item.t, now, self.config.graph.defer_max_s):
                    t_attach = max(self._force_keyframe(n, item.t) for n in item.nodes)
                    result = item.add(t_attach)
                    if result == AddResult.DEFERRED:  # still waiting on the other end
                        self.deferred.pop()
                        self.deferred.append(item)
                        continue
                else:
                    self.deferred.append(item)
                    continue
            counts[result] += 1
        return counts

    # -- solver side -------------------------------------------------------------------------

    def take(self, now: float) -> GraphDelta:
        """Hand over what was added; every chain's newest keyframe and every anchor is stamped
        `now` so a fixed-lag solver keeps them while older keyframes fall out of the window."""
        delta, self.delta = self.delta, GraphDelta()
        for key, _ in self.anchors.values():
            delta.stamps[key] = now
        for chain in self.chains.values():
            kf = chain.newest
            kf.stamp = max(now, kf.t)
            for key in (kf.key_p, kf.key_v, *kf.externals):
                delta.stamps[key] = kf.stamp
        for bias in self.biases.values():
            delta.stamps[bias.steps[-1][1]] = max(now, bias.steps[-1][0])
        return delta

    def apply_estimates(self, estimates: dict[int, np.ndarray]) -> None:
        """Copy solved values into the keyframes that have them (for prediction and guesses)."""
        for key, value in estimates.items():
            kf = self._by_key.get(key)
            if kf is None:
                continue
            if key == kf.key_p:
                kf.p = value
            else:
                kf.v = value

    def prune(self, cutoff_t: float) -> list[int]:
        """Drop keyframes older than `cutoff_t` (the solver marginalised them) but each
        chain's newest; returns the keys dropped."""
        self.window_start_t = max(self.window_start_t, cutoff_t)
        dropped: list[int] = []
        for chain in self.chains.values():
            gone = [kf for kf in chain.keyframes[:-1] if kf.t < cutoff_t]
            chain.keep([kf for kf in chain.keyframes[:-1] if kf.t >= cutoff_t] + [chain.newest])
            dropped += [k for kf in gone for k in (kf.key_p, kf.key_v)]
        for bias in self.biases.values():
            dropped += [key for t, key in bias.steps[:-1] if t < cutoff_t]
            bias.steps = [(t, k) for t, k in bias.steps[:-1] if t >= cutoff_t] + bias.steps[-1:]
        for chain in self.retired:
            dropped += [k for kf in chain.keyframes for k in (kf.key_p, kf.key_v)]
        self.retired.clear()
        for key in dropped:
            self._by_key.pop(key, None)
        self.keys.forget(dropped)
        return dropped

    # -- internals ---------------------------------------------------------------------------

    def _locate(self, node_id: str, t: float) -> Located:
        if node_id in self.anchors:
            key = self.anchors[node_id][0]
            return Located(Where.POINT, key, None, t=t)
        if t < self.window_start_t:  # it would attach to state being marginalised
            return Located(Where.TOO_OLD, t=t)
        if node_id not in self.chains:
            return Located(Where.EXTERNAL, t=t, external=self.externals.nearest(node_id, t))
        chain = self.chains[node_id]
        newest = chain.newest
        if elapsed_reaches(newest.t, t, self.config.graph.min_keyframe_dt_s):
            p, v = chain.predict(t)
            kf = self._new_keyframe(chain, t, p, v)
            return Located(Where.POINT, kf.key_p, kf.key_v, t=t)
        i = chain.index_at_or_before(t)
        if i < 0 or (i < len(chain.keyframes) - 1 and chain.keyframes[i].t < self.window_start_t):
            return Located(Where.TOO_OLD, t=t)  # between keyframes the window is dropping
        kf = chain.keyframes[i]
        if abs(t - kf.t) <= SAME_TIME_S:
            return Located(Where.POINT, kf.key_p, kf.key_v, t=t)
        if i == len(chain.keyframes) - 1:
            return Located(Where.LATER, t=t)
        return Located(Where.BETWEEN, kf.key_p, kf.key_v, kf, chain.keyframes[i + 1], t)

    def _attach(
        self,
        nodes: tuple[str, ...],
        ends: tuple[Located, ...],
        inner: Callable[[list[int], bool], gtsam.NonlinearFactor],
        t: float,
    ) -> AddResult:
        if any(e.where == Where.TOO_OLD for e in ends):
            return AddResult.TOO_OLD
        if any(e.where == Where.LATER for e in ends):
            return AddResult.DEFERRED
        keys, wraps = [], []
        for end in ends:
            if end.where == Where.POINT:
                assert end.key_p is not None
                keys.append(end.key_p)
            elif end.where == Where.EXTERNAL:
                assert end.external is not None
                keys.append(self._external_point(end.external, t, self._holder(ends)))
            else:
                key_i, key_j = self._interp_keys()
                keys.append(key_i)
                wraps.append((end, key_i, key_j))

        def compose(
            make: Callable[[list[int], bool], gtsam.NonlinearFactor],
        ) -> gtsam.NonlinearFactor:
            factor = make(keys, bool(wraps))
            for end, key_i, key_j in wraps:
                factor = interpolated(factor, end, key_i, key_j)
            return factor

        self.delta.factors.add(compose(inner))
        self._attached = keys
        self._compose_last = compose  # the same attachment, for a factor made anew
        return AddResult.ADDED

    def _attach_or_defer(
        self,
        nodes: tuple[str, ...],
        ends: tuple[Located, ...],
        inner: Callable[[list[int], bool], gtsam.NonlinearFactor],
        t: float,
        retry: Callable[[float], AddResult],
    ) -> AddResult:
        result = self._attach(nodes, ends, inner, t)
        if result == AddResult.DEFERRED:
            self.deferred.append(Deferred(t, nodes, retry))
        return result

    def _holder(self, ends: tuple[Located, ...]) -> Keyframe | None:
        """The newest keyframe a measurement attaches to (None: anchors only)."""
        held = [
            self._by_key.get(e.key_p) if e.where == Where.POINT and e.key_p else e.after
            for e in ends
            if e.where in (Where.POINT, Where.BETWEEN)
        ]
        return max((kf for kf in held if kf is not None), key=lambda kf: kf.t, default=None)

    def _external_point(self, state: ExternalState, t: float, holder: Keyframe | None) -> int:
        """A point of another graph's node at `t`, a state of this graph with that graph's
        estimate and covariance as its prior: its uncertainty is considered here, and the
        node is not moved by this graph. Its error's correlation over time is not modelled
        (a persistent offset, as the UAV's GPS bias, would not average away: the tracker adds
        it to what it reports instead). Stamped with the keyframe that holds it."""
        key = self.keys.external()
        world_p = state.at(t)
        noise = gtsam.noiseModel.Gaussian.Covariance(psd(np.asarray(state.cov_at(t), dtype=float)))
        self.delta.factors.add(gtsam.PriorFactorPoint3(key, world_p, noise))
        self.delta.values.insert(key, world_p)
        self.delta.stamps[key] = t if holder is None else holder.stamp
        if holder is not None:
            holder.externals.append(key)
        return key

    def _interp_keys(self) -> tuple[int, int]:
        """Keys of an interpolated state: they name it inside one factor and are never solved."""
        self._interp_counter += 1
        n = self._interp_counter
        return int(gtsam.symbol("i", n)), int(gtsam.symbol("j", n))

    def _force_keyframe(self, node_id: str, t: float) -> float:
        """Open a keyframe at `t` for a measurement that waited too long; returns the time
        it will attach at (the newest keyframe's own time when `t` is very close to it)."""
        chain = self.chains.get(node_id)
        if chain is None:
            return t
        if t > chain.newest.t + MIN_FORCED_DT_S:
            p, v = chain.predict(t)
            self._new_keyframe(chain, t, p, v)
            return t
        return chain.newest.t

    def _new_keyframe(
        self, chain: Chain, t: float, world_p: np.ndarray, world_v: np.ndarray
    ) -> Keyframe:
        key_p, key_v = self.keys.keyframe(chain.node_id)
        kf = Keyframe(t, key_p, key_v, np.asarray(world_p, float), np.asarray(world_v, float))
        if chain.keyframes:
            prev = chain.newest
            speed = 0.0 if chain.still else float(np.linalg.norm(prev.v[:2]))
            kf.q_in = chain.motion.q(speed, t <= chain.turn_until)
            self._add_motion_prior(prev, kf, chain)
            sigma_v = chain.motion.velocity_prior_sigma(t - prev.t)
            if chain.still:
                sigma_v = self.config.stillness.sigma_v_mps
            if sigma_v is not None:
                noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_v)
                self.delta.factors.add(gtsam.PriorFactorPoint3(key_v, np.zeros(3), noise))
        chain.append(kf)
        self._by_key[key_p] = self._by_key[key_v] = kf
        self.delta.values.insert(key_p, kf.p)
        self.delta.values.insert(key_v, kf.v)
        self.delta.stamps[key_p] = self.delta.stamps[key_v] = kf.stamp = t
        self.delta.new_keyframes.setdefault(chain.node_id, []).append(kf)
        return kf

    def _add_motion_prior(self, prev: Keyframe, kf: Keyframe, chain: Chain) -> None:
        self.delta.factors.add(interval_prior(prev, kf, chain.motion))
        kf.motion_slot, kf.motion_index = self.delta.factors.size() - 1, -1
        self.delta.motion.append(kf)
