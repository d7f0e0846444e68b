"""The states a graph holds: every node that is not an anchor is a chain of keyframes (a
position and a velocity at one time) under its motion model (white-noise acceleration,
its noise chosen per interval), and the nodes of other graphs are states given to it
(`ExternalStates`: a point with its prior at a time)."""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from factors import motion_prior_factor, ou_motion_factor
from fgloc.core.config import MotionConfig

SAME_TIME_S = 1e-6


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
    # information per second (s/m^2) pulling the velocity to zero: a Gauss-Markov velocity
    # of stationary sigma_v and time constant tau gives 1 / (sigma_v^2 tau); 0: none
    v_decay: float = 0.0
    tau_s: float = 0.0  # > 0: the velocity is Gauss-Markov with this time constant (exact)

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
        tau, sigma_v = m.velocity_tau_s, m.velocity_sigma_mps
        if tau and m.velocity_decay == "exact":  # its driving noise, the same moving or not
            q_ou = 2.0 * sigma_v**2 / tau
            return cls(q_ou, q_ou, m.speed_ref_mps, max(m.q_turn_xy, q_ou), m.q_z, tau_s=tau)
        v_decay = 1.0 / (sigma_v**2 * tau) if tau else 0.0
        return cls(m.q_static_xy, m.q_move_xy, m.speed_ref_mps, m.q_turn_xy, m.q_z, v_decay)

    def velocity_prior_sigma(self, dt_s: float) -> float | None:
        """The sigma (m/s) of a zero-velocity prior on a keyframe `dt_s` after the one
        before it, so that the pull per second is `v_decay` whatever the keyframe rate;
        None without a decay."""
        if self.v_decay <= 0.0:
            return None
        return float(np.sqrt(1.0 / (self.v_decay * max(dt_s, 1e-3))))

    def scaled(self, factor: float) -> MotionModel:
        """The same model with its horizontal noise multiplied by `factor`."""
        if factor == 1.0:
            return self
        return replace(
            self,
            q_static_xy=factor * self.q_static_xy,
            q_move_xy=factor * self.q_move_xy,
            q_turn_xy=max(self.q_turn_xy, factor * self.q_move_xy),
        )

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
    still: bool = False  # standing still by its ranges (`stillness`): zero-velocity priors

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


def interval_prior(prev: Keyframe, kf: Keyframe, motion: MotionModel) -> gtsam.NonlinearFactor:
    """The motion prior of the interval from `prev` to `kf`, with `kf`'s motion noise."""
    assert kf.q_in is not None
    keys = (prev.key_p, prev.key_v, prev.t, kf.key_p, kf.key_v, kf.t, kf.q_in)
    if motion.tau_s > 0.0:
        return ou_motion_factor(*keys, motion.tau_s)
    return motion_prior_factor(*keys)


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
