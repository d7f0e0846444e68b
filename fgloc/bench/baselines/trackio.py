"""Baselines of the TrackIO benchmark, run over the same logs as fgloc.

Both localise the UAV by TrackIO's reverse look-up (§3.4): each round, a least-squares fix
from its ranges to the ground beacons and its GPS. Then, every round, each node ranged by
the UAV (hop1 this round) is solved from the <UAV position, range> tuples of the last
aperture, and each node ranged only by other nodes (hop2) is multilaterated from those
nodes' current estimates over the round (the spatial aperture of §3.2).

- `naive`: hop1 by plain multilateration, the node taken as static over a 4 s aperture.
- `trackio`: hop1 by the location-velocity solver of eq. (2) with eq. (3), aperture reset
  when the fit's residual jumps (turn detection, §3.1.2; a residual-jump rule stands in for
  the paper's Gaussian-mixture trend test); hop2 only from low-residual hop1 anchors.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from fgloc.core.records import Altitude, Anchor, Estimate, Fix, Range, Record, vec3
from fgloc.estimator.initialize import Aperture, LvSolution, solve_lv
from fgloc.estimator.rounds import drive

APERTURE_S = 4.0
RESET_KEEP_S = 1.0
RESET_RATIO = 3.0
HOP2_WINDOW_S = 0.5
RANGE_SIGMA_M = 0.2
JUMP_GATE_M = 5.0  # a new solution this far from the prediction is not believed
HOP1_HOLD_S = 2.0
SEED_SIGMA_M = 1.5
REGATE_ROUNDS = 6  # a node solved as hop1 this recently is not re-solved as hop2
MAX_SPEED_MPS = 4.0
WALK_SIGMA_MPS = 1.5  # a person's speed: separates a walker from its mirror (see initialize)


@dataclass
class _NodeState:
    tuples: deque[tuple[float, np.ndarray, float]] = field(default_factory=deque)
    residuals: deque[float] = field(default_factory=lambda: deque(maxlen=12))
    estimate: tuple[float, np.ndarray, np.ndarray] | None = None  # t, p, v
    residual: float = np.inf
    z: float | None = None
    hop1_t: float = -np.inf
    gated: int = 0


class BaselineTracker:
    """One of the two baselines (`naive` or `trackio`), fed round by round."""

    def __init__(self, method: str, uav_id: str = "uav", period_s: float = 1.0 / 6.0) -> None:
        if method not in ("naive", "trackio"):
            raise ValueError(f"unknown baseline '{method}'")
        self.method, self.uav_id, self.period_s = method, uav_id, period_s
        self.anchors: dict[str, np.ndarray] = {}
        self.uav_gps: deque[tuple[float, np.ndarray, float]] = deque(maxlen=20)
        self.uav_pos: dict[float, np.ndarray] = {}
        self.nodes: dict[str, _NodeState] = defaultdict(_NodeState)

    def run(self, records: Iterable[Record]) -> list[Estimate]:
        out: list[Estimate] = []
        for _, estimates, _ in drive(self.update, records, self.period_s):
            out += estimates
        return out

    def update(self, records: list[Record]) -> list[Estimate]:
        uav_ranges: dict[float, list[Range]] = defaultdict(list)
        peer_ranges: list[Range] = []
        for rec in records:
            if isinstance(rec, Anchor):
                self.anchors[rec.id] = np.asarray(rec.xyz, float)
            elif isinstance(rec, Fix) and rec.id == self.uav_id:
                self.uav_gps.append((rec.t, np.asarray(rec.xyz, float), _scalar(rec.sigma)))
            elif isinstance(rec, Altitude):
                self.nodes[rec.id].z = rec.z
            elif isinstance(rec, Range):
                if self.uav_id in (rec.a, rec.b):
                    uav_ranges[rec.t].append(rec)
                else:
                    peer_ranges.append(rec)
        for t in sorted(uav_ranges):
            self._uav_fix(t, uav_ranges[t])
        out = []
        for t in sorted(uav_ranges):
            out += self._hop1(t, uav_ranges[t])
        out += self._hop2(peer_ranges, {e.id for e in out})
        return out

    # -- the UAV (reverse look-up) -----------------------------------------------------------

    def _uav_fix(self, t: float, ranges: list[Range]) -> None:
        beacons = [
            (self.anchors[_other(r, self.uav_id)], r.range)
            for r in ranges
            if _other(r, self.uav_id) in self.anchors
        ]
        gps = min(self.uav_gps, key=lambda g: abs(g[0] - t)) if self.uav_gps else None
        if len(beacons) < 3 and gps is None:
            return
        c = np.array([b[0] for b in beacons]).reshape(-1, 3)
        r = np.array([b[1] for b in beacons])

        def res(x: np.ndarray) -> np.ndarray:
            out = (np.linalg.norm(x - c, axis=1) - r) / RANGE_SIGMA_M
            if gps is not None:
                out = np.concatenate([out, (x - gps[1]) / gps[2]])
            return out

        x0 = gps[1] if gps is not None else c.mean(axis=0) + np.array([0, 0, 5.0])
        self.uav_pos[t] = least_squares(res, x0, loss="soft_l1").x

    # -- hop1 ---------------------------------------------------------------------------------

    def _hop1(self, t: float, ranges: list[Range]) -> list[Estimate]:
        c = self.uav_pos.get(t)
        if c is None:
            return []
        out = []
        for rec in ranges:
            node_id = _other(rec, self.uav_id)
            if node_id in self.anchors:
                continue
            node = self.nodes[node_id]
            node.tuples.append((t, c, rec.range))
            while node.tuples and node.tuples[0][0] < t - APERTURE_S:
                node.tuples.popleft()
            est = self._solve_hop1(node, t)
            if est is not None:
                out.append(Estimate(t, node_id, vec3(est[0]), vel=vec3(est[1])))
        out.append(Estimate(t, self.uav_id, vec3(c)))
        return out

    def _solve_hop1(self, node: _NodeState, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        ap = _aperture(node.tuples)
        if len(ap) < 6 or ap.span_s < (1.0 if node.estimate is not None else APERTURE_S - 0.5):
            return None
        if node.estimate is None:  # first fix: a static multi-start solve seeds the tracker
            seed = solve_lv(ap, t, node.z, robust=True, static=True)
            if seed is None or seed.ambiguous or seed.sigma_p_m > SEED_SIGMA_M:
                return None
            guess, guess_v = seed.world_p, np.zeros(3)
        else:
            guess, guess_v = node.estimate[1], node.estimate[2]
        sol = solve_lv(
            ap,
            t,
            node.z,
            guess_p=guess,
            guess_v=guess_v,
            squared=self.method == "trackio",
            robust=True,
            static=self.method == "naive",
            multi_start=False,
            max_speed_mps=MAX_SPEED_MPS,
            vel_sigma_mps=WALK_SIGMA_MPS,
        )
        if sol is None:
            return None
        return self._accept_hop1(node, sol, t)

    def _accept_hop1(
        self, node: _NodeState, sol: LvSolution | _Extrapolated, t: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        if node.estimate is not None:
            t0, p0, v0 = node.estimate
            if np.linalg.norm(sol.world_p - (p0 + (t - t0) * v0)) > JUMP_GATE_M:
                node.gated += 1
                if node.gated > REGATE_ROUNDS:  # the track is lost: seed again
                    node.estimate, node.gated = None, 0
                    return None
                sol = _Extrapolated(p0 + (t - t0) * v0, v0, sol.rms_sigmas)
            else:
                node.gated = 0
        if self.method == "trackio":
            sol = self._adapt_aperture(node, sol, t) or sol
        node.estimate, node.residual = (t, sol.world_p, sol.world_v), sol.rms_sigmas
        node.hop1_t = t
        return sol.world_p, sol.world_v

    def _adapt_aperture(
        self, node: _NodeState, sol: LvSolution | _Extrapolated, t: float
    ) -> _Extrapolated | None:
        """A residual far above its recent median marks a turn: keep only the last second."""
        rms = sol.rms_sigmas
        history = list(node.residuals)
        node.residuals.append(rms)
        if len(history) < 6 or rms < RESET_RATIO * float(np.median(history)):
            return None
        while node.tuples and node.tuples[0][0] < t - RESET_KEEP_S:
            node.tuples.popleft()
        node.residuals.clear()
        if node.estimate is None:
            return None
        t0, p0, v0 = node.estimate  # footnote 2: keep reporting from the previous aperture
        return _Extrapolated(p0 + (t - t0) * v0, v0, rms)

    # -- hop2 ---------------------------------------------------------------------------------

    def _hop2(self, ranges: list[Range], done: set[str]) -> list[Estimate]:
        by_node: dict[str, list[tuple[float, str, float]]] = defaultdict(list)
        for rec in ranges:
            for node_id, other in ((rec.a, rec.b), (rec.b, rec.a)):
                recent_hop1 = rec.t - self.nodes[node_id].hop1_t < HOP1_HOLD_S
                if node_id not in done and node_id not in self.anchors and not recent_hop1:
                    by_node[node_id].append((rec.t, other, rec.range))
        out = []
        for node_id, rows in by_node.items():
            est = self._multilaterate(node_id, rows)
            if est is not None:
                out.append(Estimate(max(r[0] for r in rows), node_id, vec3(est)))
        return out

    def _multilaterate(
        self, node_id: str, rows: list[tuple[float, str, float]]
    ) -> np.ndarray | None:
        node = self.nodes[node_id]
        limit = 3.0 if self.method == "trackio" else np.inf  # only confident hop1 anchors
        anchors = [
            (est[1], r)
            for _, o, r in rows
            if (est := self.nodes[o].estimate) is not None and self.nodes[o].residual <= limit
        ]
        if len(anchors) < 3:
            return None
        c = np.array([a[0] for a in anchors])
        r = np.array([a[1] for a in anchors])
        z = node.z

        def res(x: np.ndarray) -> np.ndarray:
            p = np.array([x[0], x[1], z]) if z is not None else x
            return np.linalg.norm(p - c, axis=1) - r

        x0 = node.estimate[1] if node.estimate is not None else c.mean(axis=0)
        x0 = x0[:2] if z is not None else x0
        fit = least_squares(res, x0, loss="soft_l1")
        p = np.array([fit.x[0], fit.x[1], z]) if z is not None else fit.x
        node.estimate, node.residual = (max(t for t, _, _ in rows), p, np.zeros(3)), 0.0
        return p


@dataclass
class _Extrapolated:
    world_p: np.ndarray
    world_v: np.ndarray
    rms_sigmas: float


def _aperture(tuples: Iterable[tuple[float, np.ndarray, float]]) -> Aperture:
    rows = list(tuples)
    return Aperture(
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]),
        np.full(len(rows), RANGE_SIGMA_M),
    )


def _other(rec: Range, node_id: str) -> str:
    return rec.b if rec.a == node_id else rec.a


def _scalar(sigma: float | tuple[float, float, float]) -> float:
    return float(np.mean(sigma)) if isinstance(sigma, tuple) else float(sigma)
