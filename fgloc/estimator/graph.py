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

import bisect
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

import gtsam
import numpy as np

from factors import RangeEnd, motion_prior_factor
from factors.registry import MODELS, MeasurementModel
from fgloc.core.config import EstimatorConfig, MotionConfig
from fgloc.core.keys import KeyAllocator
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches

SAME_TIME_S = 1e-6
MIN_FORCED_DT_S = 0.02  # a forced keyframe closer than this shares its neighbour's time


@dataclass(frozen=True)
class ExternalState:
    """A node estimated by another graph (upstream), as that graph gives it: a position at
    `t`, its velocity and the position's covariance (m^2)."""

    node_id: str
    t: float
    world_p: np.ndarray
    world_v: np.ndarray
    cov_p: np.ndarray
    q_m2_s3: np.ndarray | None = None  # its motion noise, to grow the covariance with time

    def at(self, t: float) -> np.ndarray:
        return self.world_p + (t - self.t) * self.world_v

    def cov_at(self, t: float) -> np.ndarray:
        """The position covariance at `t`, grown by the motion noise (white-noise
        acceleration: q |dt|^3 / 3) for the time it is moved on."""
        if self.q_m2_s3 is None:
            return self.cov_p
        return self.cov_p + np.diag(self.q_m2_s3) * abs(t - self.t) ** 3 / 3.0


class ExternalStates:
    """The states of other graphs' nodes that this graph's measurements name, by node and time
    (a range to the UAV in a node's graph: the UAV as its own graph solved it then). The
    nearest state in time is used, moved on by its velocity; those older than `keep_s` go."""

    def __init__(self, keep_s: float = 30.0) -> None:
        self.keep_s = keep_s
        self._by_node: dict[str, list[ExternalState]] = {}

    def __contains__(self, node_id: object) -> bool:
        return node_id in self._by_node

    def put(self, node_id: str, state: ExternalState) -> None:
        states = self._by_node.setdefault(node_id, [])
        i = bisect.bisect_left([s.t for s in states], state.t)
        if i < len(states) and abs(states[i].t - state.t) <= SAME_TIME_S:
            states[i] = state
        else:
            states.insert(i, state)

    def nearest(self, node_id: str, t: float) -> ExternalState:
        states = self._by_node[node_id]
        times = [s.t for s in states]
        i = bisect.bisect_left(times, t)
        near = [j for j in (i - 1, i) if 0 <= j < len(states)]
        return states[min(near, key=lambda j: abs(times[j] - t))]

    def prune(self, now: float) -> None:
        for node_id in list(self._by_node):
            kept = [s for s in self._by_node[node_id] if s.t >= now - self.keep_s]
            self._by_node[node_id] = kept or self._by_node[node_id][-1:]

    def var_h(self, node_id: str, t: float) -> float:
        """Variance (m^2, per horizontal axis) of the node's position near `t`."""
        cov = self.nearest(node_id, t).cov_at(t)
        return 0.5 * float(cov[0, 0] + cov[1, 1])


@dataclass
class Keyframe:
    t: float
    key_p: int
    key_v: int
    p: np.ndarray
    v: np.ndarray
    q_in: np.ndarray | None = None  # motion noise of the interval ending here
    # the motion prior of that interval: its place in its delta's factors, and in the
    # solver's graph once solved (-1: not known), so that a turn can loosen it
    motion_slot: int = -1
    motion_index: int = -1
    stamp: float = 0.0  # the solver's timestamp of its keys (a chain's newest: refreshed)
    # points of other graphs' nodes measured from this keyframe: stamped with it, so a
    # windowed solver marginalises them together (a point left alone with its keyframe
    # gone is a variable without factors, which iSAM2's marginalisation cannot remove)
    externals: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class MotionModel:
    """How a node's motion noise is chosen per interval (see MotionConfig)."""

    q_static_xy: float
    q_move_xy: float
    speed_ref_mps: float
    q_turn_xy: float
    q_z: float

    @classmethod
    def constant(cls, q_xy: float, q_z: float) -> MotionModel:
        return cls(q_xy, q_xy, 1.0, q_xy, q_z)

    @classmethod
    def of_node(cls, m: MotionConfig, node_id: str, has_fixes: bool = False) -> MotionModel:
        """A node's model: its override, the fast one of nodes with absolute fixes, or the
        indoor one whose noise grows with speed."""
        if node_id in m.overrides:
            return cls.constant(*m.overrides[node_id])
        if has_fixes:
            return cls.constant(m.q_fixed_xy, m.q_fixed_z)
        return cls(m.q_static_xy, m.q_move_xy, m.speed_ref_mps, m.q_turn_xy, m.q_z)

    def q(self, speed_mps: float, turning: bool) -> np.ndarray:
        if turning:
            q_xy = self.q_turn_xy
        else:
            w = min(1.0, speed_mps / self.speed_ref_mps)
            q_xy = self.q_static_xy + w * (self.q_move_xy - self.q_static_xy)
        return np.array([q_xy, q_xy, self.q_z])


@dataclass
class Chain:
    """The live keyframes of one node, oldest first, and its motion model."""

    node_id: str
    motion: MotionModel
    keyframes: list[Keyframe] = field(default_factory=list)
    times: list[float] = field(default_factory=list)  # the keyframes' times, for bisection
    turn_until: float = -np.inf

    @property
    def newest(self) -> Keyframe:
        return self.keyframes[-1]

    def append(self, kf: Keyframe) -> None:
        self.keyframes.append(kf)
        self.times.append(kf.t)

    def keep(self, keyframes: list[Keyframe]) -> None:
        self.keyframes = keyframes
        self.times = [kf.t for kf in keyframes]

    def index_at_or_before(self, t: float) -> int:
        return bisect.bisect_right(self.times, t + SAME_TIME_S) - 1

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at `t`, extrapolated from the nearest keyframe before it."""
        kf = self.keyframes[max(self.index_at_or_before(t), 0)]
        return kf.p + (t - kf.t) * kf.v, kf.v


class Where(Enum):
    POINT = "point"  # a keyframe at the measurement's time
    BETWEEN = "between"  # between two live keyframes: interpolate
    LATER = "later"  # just after the newest keyframe: wait for the next
    TOO_OLD = "too old"  # before every live keyframe
    EXTERNAL = "external"  # a node of another graph: a point with its prior, at that time


@dataclass(frozen=True)
class Located:
    """Where one end of a measurement attaches to the graph."""

    where: Where
    key_p: int | None = None  # the keyframe (POINT) or the one before (BETWEEN)
    key_v: int | None = None
    before: Keyframe | None = None
    after: Keyframe | None = None
    t: float = 0.0
    external: ExternalState | None = None


class AddResult(Enum):
    ADDED = "added"
    DEFERRED = "deferred"
    TOO_OLD = "too old"


@dataclass
class AddedRange:
    """A range that went into the graph, kept to compute its residual after the solve."""

    t: float
    a: str
    b: str
    range_m: float
    sigma_m: float
    end_a: RangeEnd
    end_b: RangeEnd
    weight: float = 1.0  # the robust weight it was given from its innovation
    innovation_m: float | None = None
    innovation_sigma_m: float | None = None
    interpolated: bool = False  # its factor holds `weight` (no kernel; `Reweighable`)


@dataclass
class Reweighable:
    """An interpolated range, whose factor cannot carry a robust kernel: its weight is kept
    here and re-decided at the current estimate (`build(weight)` makes its factor anew).
    `slot` is its place in the delta's factors; the solver fills in `index`, its place in the
    solver's graph."""

    t: float
    range_m: float
    sigma_m: float  # the range's own sigma
    kernel_sigma_m: float  # the width the Huber kernel is taken at (the innovation's sigma)
    weight: float
    end_a: RangeEnd
    end_b: RangeEnd
    build: Callable[[float], gtsam.NonlinearFactor]
    slot: int
    index: int = -1


@dataclass
class BiasChain:
    """The wandering error of one node's fixes: one state per step, linked by a
    random walk or a Gauss-Markov step (`GraphBuilder._bias_step`)."""

    node_id: str
    steps: list[tuple[float, int]] = field(default_factory=list)  # (start time, key)


@dataclass
class GraphDelta:
    """What the builder added since the last `take()`: for one solver update."""

    factors: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    stamps: dict[int, float] = field(default_factory=dict)
    ranges: list[AddedRange] = field(default_factory=list)
    new_keyframes: dict[str, list[Keyframe]] = field(default_factory=dict)
    reweighable: list[Reweighable] = field(default_factory=list)
    removals: list[int] = field(default_factory=list)  # solver indices of replaced factors
    motion: list[Keyframe] = field(default_factory=list)  # motion priors added (slots set)


@dataclass
class Deferred:
    """A measurement waiting for its node's next keyframe; `add(t)` retries it at time t."""

    t: float
    nodes: tuple[str, ...]
    add: Callable[[float], AddResult]


class GraphBuilder:
    """Turns measurements into factors and initial values, and keeps each node's keyframes."""

    def __init__(self, config: EstimatorConfig, keys: KeyAllocator | None = None) -> None:
        self.config = config
        self.keys = keys or KeyAllocator()
        self.anchors: dict[str, tuple[int, np.ndarray]] = {}
        self.externals = ExternalStates()
        self.chains: dict[str, Chain] = {}
        self.retired: list[Chain] = []
        self.biases: dict[str, BiasChain] = {}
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
    ) -> AddResult:
        """Add one range between two known nodes. `weight` (0..1] is the robust weight the
        caller gave it from its innovation (`innovation_m`, of sigma `kernel_sigma_m`), used
        where the factor cannot carry a kernel; such a factor is listed in the delta's
        `reweighable`, to be weighed again later."""
        end_a, end_b = self._locate(a, t), self._locate(b, t)
        model, z = MODELS["range"], np.array([range_m])
        result = self._attach((a, b), (end_a, end_b), self._inner(model, z, sigma_m, weight), t)
        if result == AddResult.DEFERRED:
            self.deferred.append(
                Deferred(
                    t,
                    (a, b),
                    lambda t_: self.add_range(
                        t_, a, b, range_m, sigma_m, weight, kernel_sigma_m, innovation_m
                    ),
                )
            )
        elif result == AddResult.ADDED:
            ra, rb = _range_end(end_a, self._attached[0]), _range_end(end_b, self._attached[1])
            self.delta.ranges.append(
                AddedRange(t, a, b, range_m, sigma_m, ra, rb, weight, innovation_m, kernel_sigma_m)
            )
            if Where.BETWEEN in (end_a.where, end_b.where):
                compose = self._compose_last
                self.delta.reweighable.append(
                    Reweighable(
                        t,
                        range_m,
                        sigma_m,
                        kernel_sigma_m if kernel_sigma_m is not None else sigma_m,
                        weight,
                        ra,
                        rb,
                        lambda w: compose(self._inner(model, z, sigma_m, w)),
                        self.delta.factors.size() - 1,
                    )
                )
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
            self._add_motion_prior(prev, kf)
        return len(loosened)

    def reweigh(self, item: Reweighable, weight: float) -> None:
        """Replace an interpolated range's factor by one with a new robust weight."""
        self.delta.removals.append(item.index)
        self.delta.factors.add(item.build(weight))
        self.delta.reweighable.append(
            replace(item, weight=weight, slot=self.delta.factors.size() - 1, index=-1)
        )

    def add_fix(self, t: float, node_id: str, world_z: np.ndarray, sigma: np.ndarray) -> AddResult:
        """An absolute fix: through the node's bias state when modelled (the fix then carries
        only its white noise), else with its whole sigma."""
        end = self._locate(node_id, t)
        sigma = np.broadcast_to(sigma, (3,)).astype(float)
        cfg = self.config.fix
        key_b = self._bias_key(node_id, t, sigma) if cfg.bias else None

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
            if interpolated:
                return model.build(keys, measured, sigma_m / np.sqrt(weight), None)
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
                factor = _interpolated(factor, end, key_i, key_j)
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
        noise = gtsam.noiseModel.Gaussian.Covariance(_psd(np.asarray(state.cov_at(t), dtype=float)))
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
            kf.q_in = chain.motion.q(float(np.linalg.norm(prev.v[:2])), t <= chain.turn_until)
            self._add_motion_prior(prev, kf)
        chain.append(kf)
        self._by_key[key_p] = self._by_key[key_v] = kf
        self.delta.values.insert(key_p, kf.p)
        self.delta.values.insert(key_v, kf.v)
        self.delta.stamps[key_p] = self.delta.stamps[key_v] = kf.stamp = t
        self.delta.new_keyframes.setdefault(chain.node_id, []).append(kf)
        return kf

    def _add_motion_prior(self, prev: Keyframe, kf: Keyframe) -> None:
        self.delta.factors.add(interval_prior(prev, kf))
        kf.motion_slot, kf.motion_index = self.delta.factors.size() - 1, -1
        self.delta.motion.append(kf)

    def _bias_key(self, node_id: str, t: float, sigma: np.ndarray) -> int:
        chain = self.biases.setdefault(node_id, BiasChain(node_id))
        if chain.steps and not elapsed_reaches(chain.steps[-1][0], t, self.config.fix.bias_step_s):
            return chain.steps[-1][1]
        key = self.keys.bias(node_id)
        zero = np.zeros(3)
        if chain.steps:
            t_prev, key_prev = chain.steps[-1]
            self.delta.factors.add(self._bias_step(key_prev, key, max(t - t_prev, 1e-3), sigma))
        else:
            noise = gtsam.noiseModel.Diagonal.Sigmas(sigma)
            self.delta.factors.add(gtsam.PriorFactorPoint3(key, zero, noise))
        chain.steps.append((t, key))
        self.delta.values.insert(key, zero)
        self.delta.stamps[key] = t
        return key

    def _bias_step(
        self, key_prev: int, key: int, dt_s: float, sigma: np.ndarray
    ) -> gtsam.NonlinearFactor:
        """How a fix bias moves over `dt_s`: a first-order Gauss-Markov process of the fix's
        own sigma and correlation time `fix.bias_tau_s` (b' = phi b + w, phi = exp(-dt/tau),
        w of variance sigma^2 (1 - phi^2): it wanders, but stays near its sigma), a linear
        factor; with tau 0, a random walk of `fix.bias_walk_m_sqrt_s`."""
        cfg = self.config.fix
        if cfg.bias_tau_s <= 0.0:
            step = cfg.bias_walk_m_sqrt_s * np.sqrt(dt_s)
            noise = gtsam.noiseModel.Isotropic.Sigma(3, step)
            return gtsam.BetweenFactorPoint3(key_prev, key, np.zeros(3), noise)
        phi = float(np.exp(-dt_s / cfg.bias_tau_s))
        walk = gtsam.noiseModel.Diagonal.Sigmas(sigma * np.sqrt(1.0 - phi**2))
        linear = gtsam.JacobianFactor(key_prev, phi * np.eye(3), key, -np.eye(3), np.zeros(3), walk)
        at_zero = gtsam.Values()
        at_zero.insert(key_prev, np.zeros(3))
        at_zero.insert(key, np.zeros(3))
        return gtsam.LinearContainerFactor(linear, at_zero)


PSD_FLOOR_M2 = 1e-6


def interval_prior(prev: Keyframe, kf: Keyframe) -> gtsam.NonlinearFactor:
    """The motion prior of the interval from `prev` to `kf`, with `kf`'s motion noise."""
    assert kf.q_in is not None
    return motion_prior_factor(prev.key_p, prev.key_v, prev.t, kf.key_p, kf.key_v, kf.t, kf.q_in)


def intervals_to_loosen(
    chain: Chain, t0: float, t1: float, edge_t: float = -np.inf
) -> list[tuple[Keyframe, Keyframe, np.ndarray]]:
    """The intervals (keyframe before, keyframe after, the turn's motion noise) of a chain
    that overlap `t0`..`t1`, start after `edge_t`, are in a solver's graph (their motion
    prior's index is known) and do not have the turn's noise already."""
    out = []
    for prev, kf in zip(chain.keyframes, chain.keyframes[1:], strict=False):
        if kf.t < t0 or prev.t > t1 or prev.t < edge_t or kf.motion_index < 0:
            continue
        q = chain.motion.q(float(np.linalg.norm(prev.v[:2])), True)
        if kf.q_in is None or not np.all(kf.q_in >= q):
            out.append((prev, kf, q))
    return out


def _psd(cov: np.ndarray) -> np.ndarray:
    """`cov` made symmetric with eigenvalues of at least PSD_FLOOR_M2 (as it is if they are)."""
    sym = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(sym - PSD_FLOOR_M2 * np.eye(len(sym)))
        return sym
    except np.linalg.LinAlgError:
        w, u = np.linalg.eigh(sym)
        return (u * np.maximum(w, PSD_FLOOR_M2)) @ u.T


def _interpolated(
    inner: gtsam.NonlinearFactor, end: Located, key_i: int, key_j: int
) -> gtsam.NonlinearFactor:
    """Wrap `inner` so that its state `key_i` is the GP interpolation at `end.t` between the
    keyframes around it."""
    before, after = end.before, end.after
    assert before is not None and after is not None and after.q_in is not None
    assert isinstance(inner, gtsam.NoiseModelFactor)
    return gtsam.WnoaInterpFactorPoint3(
        inner,
        {
            gtsam.StateData(before.key_p, before.key_v, before.t),
            gtsam.StateData(after.key_p, after.key_v, after.t),
        },
        {gtsam.StateData(key_i, key_j, end.t)},
        after.q_in,
        True,
    )


def _range_end(end: Located, key: int | None = None) -> RangeEnd:
    """The end of a range as seen after the solve: a keyframe and a time offset from it
    (an external point: the key it was given)."""
    if end.where == Where.EXTERNAL:
        return RangeEnd(key)
    if end.where == Where.BETWEEN:
        assert end.before is not None
        return RangeEnd(end.before.key_p, end.before.key_v, end.t - end.before.t)
    return RangeEnd(end.key_p, end.key_v, 0.0)
