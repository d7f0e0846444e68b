"""A tag's own estimator (PnPLoc's privacy property): from the messages it overhears to its
position, on the tag, with nothing sent anywhere.

`TagFilter` is a constant-velocity filter over one tag's TDoAs, in numpy alone, every step
vectorised over the TDoAs of an update (about one round of the anchors' schedule), which
it takes as one batch at their mean time, each TDoA at its own time through the velocity:

- overheard exchanges become TDoAs by eq. 3 (`tdoas_from_intervals`, the same checks as
  `tdoa_from_overheard`); TDoAs heard below `tdoa.min_rx_dbm` are dropped;
- each TDoA's variance is its sigma (with the range model's floor and NLOS term) times how
  many independent errors the tag's recent TDoAs carry (`fgloc.systems.pnploc.sharing`, per batch);
- TDoAs failing the innovation chi-square test are dropped (as the graph's frontend does),
  the rest go into an iterated EKF update with Huber weights;
- when the batch's TDoAs alone put the tag somewhere its prediction does not allow (a
  chi-square test on the horizontal shift), it is turning and its motion noise is raised;
- the reported covariance is scaled by how long its residuals persist per anchor pair
  (`fgloc.estimator.correlation`: a static tag behind a wall sees the same excess for
  minutes);
- it enters from the robust fit of the graph's TDoA-only entry (`fgloc.systems.pnploc.entry`).

The model's numbers (motion noise, sigmas, kernel, entry prior) are the estimator's
configuration, so it agrees with `fgloc track` on what the radio is.

Example, on the tag::

    tag = TagFilter({"A1": (0, 0, 2.5), "A2": (20, 0, 2.0), ...}, tag_id="me")
    for messages in radio.rounds():          # twr_overheard (or tdoa) records it heard
        estimate = tag.update(messages)      # an Estimate, or None while entering
"""

from __future__ import annotations

import operator
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from factors import huber_weights
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Anchor, Estimate, Record, Tdoa, TwrOverheard, mat3, vec3
from fgloc.core.results import NodeStatus
from fgloc.estimator.chains import MotionModel
from fgloc.estimator.correlation import PairCorrelation
from fgloc.estimator.gate import GATE_CHI2_1DOF
from fgloc.estimator.pending import entry_prior
from fgloc.systems.pnploc.anchor_check import AnchorCheck
from fgloc.systems.pnploc.arrivals import anchor_residuals, anchor_weights
from fgloc.systems.pnploc.entry import ENTRY_WINDOW_S, entry_rows, solve_tdoa_position
from fgloc.systems.pnploc.gdop import gdop_of_gradients, tdoa_gradients
from fgloc.systems.pnploc.noise_scale import ENTRY_MAX_SCALE, NoiseScale
from fgloc.systems.pnploc.overheard import C_MPS, tdoas_from_intervals
from fgloc.systems.pnploc.turns import shift_fails

ITERATIONS = 3  # Gauss-Newton steps of the iterated update at most
MIN_KEPT_SHARE = 0.2  # an update keeping fewer of its TDoAs than this does not fit ...
MISFIT_UPDATES = 5  # ... and after this many in a row the tag enters afresh
DEFAULT_TDOA_SIGMA_M = 0.15


_NUMBERS = operator.attrgetter("t", "ra", "da", "rb", "db", "rt1", "rt2", "rx_dbm")


@dataclass
class _Batch:
    """An update's TDoAs: times (s), anchor indices, TDoAs (m), variances (m²)."""

    t_s: np.ndarray
    ia: np.ndarray
    ib: np.ndarray
    tdoa_m: np.ndarray
    var_m2: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    def take(self, keep: np.ndarray) -> _Batch:
        return _Batch(
            self.t_s[keep], self.ia[keep], self.ib[keep], self.tdoa_m[keep], self.var_m2[keep]
        )

    @staticmethod
    def join(a: _Batch, b: _Batch) -> _Batch:
        return _Batch(
            *(
                np.concatenate([x, y])
                for x, y in zip(vars(a).values(), vars(b).values(), strict=True)
            )
        )


class TagFilter:
    def __init__(
        self,
        anchors: Mapping[str, tuple[float, float, float] | np.ndarray],
        config: EstimatorConfig | None = None,
        tag_id: str = "tag",
    ) -> None:
        self.config = config or EstimatorConfig()
        self.tag_id = tag_id
        self.motion = MotionModel.of_node(self.config.motion, tag_id)  # as the graph's tags
        self.counts: dict[str, int] = {}
        self.warnings: list[str] = []
        self.names: list[str] = []
        self.index: dict[str, int] = {}
        self.world_anchors = np.zeros((0, 3))
        for name, xyz in anchors.items():
            self._anchor(name, xyz)
        self.x: np.ndarray | None = None  # p (3), v (3), at `t`
        self.P = np.zeros((6, 6))
        self.t = 0.0
        self.z_m: tuple[float, float] | None = None  # its known height and sigma
        self.turn_until = -np.inf
        self.pending: _Batch | None = None
        self.recent: deque[tuple[float, int, frozenset[int]]] = deque()  # sharing window
        self.persistence = PairCorrelation(self.config.range.kernel_k)
        self.check = AnchorCheck() if self.config.tdoa.anchor_check else None
        tau = self.config.tdoa.noise_scale_tau_s
        self.noise = NoiseScale(tau) if tau is not None else None
        self.first_t, self.last_t, self.measured = np.inf, -np.inf, 0
        self.misfits = 0  # updates in a row that kept under `MIN_KEPT_SHARE` of their TDoAs
        self.z_new = False  # a height arrived since the last update
        self.reason = "not localisable yet: no TDoAs heard"

    def status(self, now: float | None = None) -> NodeStatus:
        """Tracking, or pending with why; lost when `now` is `online.lost_s` past its last
        TDoA."""
        seen = dict(
            first_t=self.first_t if np.isfinite(self.first_t) else None,
            last_t=self.last_t if np.isfinite(self.last_t) else None,
            measurements=self.measured,
        )
        if self.x is None:
            return NodeStatus(self.tag_id, "pending", self.reason, **seen)  # type: ignore[arg-type]
        if now is not None and now - self.last_t > self.config.online.lost_s:
            reason = f"lost: no TDoA for {now - self.last_t:.1f} s"
            return NodeStatus(self.tag_id, "lost", reason, **seen)  # type: ignore[arg-type]
        return NodeStatus(self.tag_id, "tracking", "", **seen)  # type: ignore[arg-type]

    def update(self, messages: Iterable[Record]) -> Estimate | None:
        """Take what the tag heard since the last update; its estimate (None while it
        cannot be localised yet)."""
        batch = self._read(messages)
        if batch is None or not len(batch):
            return None
        ahead = _after_a_gap(batch.t_s, self.config.online.lost_s)
        if ahead.any():  # a clock jump or a corrupt time, not a tag that moved on
            self._count("unused: tdoa far ahead of the update's other records", int(ahead.sum()))
            batch = batch.take(~ahead)
        if self.misfits >= MISFIT_UPDATES:  # its TDoAs stopped fitting: enter afresh
            self._count("re-entered: its TDoAs stopped fitting the track", 1)
            self.x, self.pending, self.misfits = None, None, 0
        self.first_t = min(self.first_t, float(batch.t_s[0]))
        self.last_t = max(self.last_t, float(batch.t_s[-1]))
        self.measured += len(batch)
        if self.x is None or batch.t_s.max() - self.t > self.config.online.lost_s:
            return self._enter(batch)
        return self._step(batch)

    # -- input -------------------------------------------------------------------------------

    def _anchor(self, name: str, xyz: tuple[float, float, float] | np.ndarray) -> None:
        """A new anchor; one told again keeps its first position (as the graph engines
        do), and a move beyond its survey's noise is counted and warned of."""
        world_p = np.asarray(xyz, dtype=float)
        if name in self.index:
            moved = float(np.linalg.norm(world_p - self.world_anchors[self.index[name]]))
            if moved <= 3.0 * self.config.anchor.exact_sigma_m:
                self._count("anchor records repeated", 1)
                return
            self._count("anchor records conflicting (first definition kept)", 1)
            warning = (
                f"anchor '{name}' redefined {moved:.2f} m from its first position; "
                "the first definition is kept"
            )
            if warning not in self.warnings:
                self.warnings.append(warning)
            return
        self.index[name] = len(self.names)
        self.names.append(name)
        self.world_anchors = np.vstack([self.world_anchors, world_p])

    def _read(self, messages: Iterable[Record]) -> _Batch | None:
        overheard: list[TwrOverheard] = []
        tdoas: list[Tdoa] = []
        index, unused = self.index, 0
        for rec in messages:
            kind = type(rec)  # not isinstance: this loop sees every record the tag hears
            if kind is TwrOverheard or kind is Tdoa:
                if rec.tag == self.tag_id and rec.a in index and rec.b in index:  # type: ignore[union-attr]
                    (overheard if kind is TwrOverheard else tdoas).append(rec)  # type: ignore[arg-type]
                else:
                    unused += 1
            elif isinstance(rec, Anchor):
                self._anchor(rec.id, rec.xyz)
            elif isinstance(rec, Altitude) and rec.id == self.tag_id:
                self.z_m = (rec.z, rec.sigma or self.config.altitude.sigma_m)
                self.z_new = True
        self._count("unused: not this tag's, or an anchor not known", unused)
        parts = [p for p in (self._converted(overheard), self._direct(tdoas)) if p is not None]
        if not parts:
            return None
        batch = parts[0] if len(parts) == 1 else _Batch.join(*parts)
        return batch.take(np.argsort(batch.t_s, kind="stable"))

    def _converted(self, recs: list[TwrOverheard]) -> _Batch | None:
        if not recs:
            return None
        index = self.index
        ia = np.array([index[r.a] for r in recs])
        ib = np.array([index[r.b] for r in recs])
        rows = np.array([_NUMBERS(r) for r in recs], dtype=float)  # t, 6 intervals, rx (nan)
        rho = np.linalg.norm(self.world_anchors[ib] - self.world_anchors[ia], axis=1) / C_MPS
        tdoa_m, ok = tdoas_from_intervals(rows[:, 1:7], rho)
        self._count("unused: twr_overheard failing the exchange checks", int((~ok).sum()))
        sigma = np.full(len(recs), DEFAULT_TDOA_SIGMA_M)
        return self._admitted(_Batch(rows[:, 0], ia, ib, tdoa_m, sigma), rows[:, 7], ok)

    def _direct(self, recs: list[Tdoa]) -> _Batch | None:
        if not recs:
            return None
        batch = _Batch(
            np.array([r.t for r in recs]),
            np.array([self.index[r.a] for r in recs]),
            np.array([self.index[r.b] for r in recs]),
            np.array([r.tdoa for r in recs]),
            np.array([r.sigma or DEFAULT_TDOA_SIGMA_M for r in recs]),
        )
        rx = np.array([np.nan if r.rx_dbm is None else r.rx_dbm for r in recs])
        return self._admitted(batch, rx, np.ones(len(recs), dtype=bool))

    def _admitted(self, batch: _Batch, rx_dbm: np.ndarray, ok: np.ndarray) -> _Batch:
        """Heard strongly enough; sigmas become variances with the range model's floor and
        NLOS term."""
        floor = self.config.tdoa.min_rx_dbm
        if floor is not None:
            weak = ok & (rx_dbm < floor)
            self._count("dropped: tdoa heard below tdoa.min_rx_dbm", int(weak.sum()))
            ok = ok & ~weak
        cfg = self.config.range
        batch.var_m2 = np.maximum(batch.var_m2, cfg.sigma_floor_m) ** 2 + cfg.extra_sigma_m**2
        return batch.take(ok)

    def _count(self, what: str, n: int) -> None:
        if n:
            self.counts[what] = self.counts.get(what, 0) + n

    # -- entry -------------------------------------------------------------------------------

    def _enter(self, batch: _Batch) -> Estimate | None:
        joined = batch if self.pending is None else _Batch.join(self.pending, batch)
        joined = joined.take(np.argsort(joined.t_s, kind="stable"))
        self.pending = joined.take(joined.t_s >= joined.t_s[-1] - ENTRY_WINDOW_S)
        rows = self.pending.take(np.array(entry_rows(list(range(len(self.pending))))))
        fix = solve_tdoa_position(
            self.world_anchors[rows.ia],
            self.world_anchors[rows.ib],
            rows.tdoa_m,
            np.sqrt(rows.var_m2),
            self.z_m[0] if self.z_m is not None else None,
            rows.t_s,
            ENTRY_MAX_SCALE if self.noise is not None else 1.0,
        )
        if fix is None or fix.ambiguous:
            pairs = len(set(zip(rows.ia.tolist(), rows.ib.tolist(), strict=True)))
            self.reason = (
                f"not localisable yet: {pairs} anchor pair(s) heard, fewer than three"
                if pairs < 3
                else "not localisable yet: ambiguous, mirrored through the anchors' plane"
                if fix is not None
                else f"not localisable yet: {len(rows)} TDoAs do not fit one track"
            )
            return None
        cfg = self.config.init
        z_floor = self.z_m[1] if self.z_m is not None else 1.0
        t_mid = 0.5 * (rows.t_s[0] + rows.t_s[-1])
        world_v = fix.world_v if fix.world_v is not None else np.zeros(3)
        self.t = float(rows.t_s[-1])
        self.x = np.concatenate([fix.world_p + (self.t - t_mid) * world_v, world_v])
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = entry_prior(fix.cov_p, cfg.prior_inflation, cfg.min_prior_sigma_m, z_floor)
        self.P[3:, 3:] = np.eye(3) * cfg.vel_sigma_mps**2
        self.pending = None
        if self.noise is not None:  # the entry's estimate of how noisy its TDoAs are
            self.noise.at_least(fix.scale)
        self._count("entered from TDoAs", 1)
        return self._estimate(rows)

    # -- tracking ----------------------------------------------------------------------------

    def _step(self, batch: _Batch) -> Estimate:
        """Predict to the batch's middle (a late batch stays at the state's time), gate and
        weigh each TDoA on its own variance, update on the variance its shared errors
        leave (`sharing`), then the height if a new one came."""
        t_ref = max(float(np.mean(batch.t_s)), self.t)
        self._predict(t_ref)
        shared = self._sharing(batch)
        batch.t_s = batch.t_s - t_ref
        if self.noise is not None:  # as noisy as its recent innovations say
            batch.var_m2 = batch.var_m2 * self.noise.scale
        kept, h, H = self._gate(batch)
        self.misfits = self.misfits + 1 if kept.mean() < MIN_KEPT_SHARE else 0
        used = batch.take(kept)
        ends = self._arrival_weights(used, h[kept]) if len(used) else None
        grad = self._iterated_update(used, (h[kept], H[kept]), shared, ends) if len(used) else None
        if self.z_m is not None and self.z_new:
            self._height_update()
            self.z_new = False
        return self._estimate(used, grad)

    def _arrival_weights(self, b: _Batch, h: np.ndarray) -> np.ndarray | None:
        """Each TDoA's weight from its ends' arrivals (`arrivals.py`), where
        `tdoa.arrival_weights` is on."""
        if not self.config.tdoa.arrival_weights:
            return None
        return anchor_weights(b.ia, b.ib, b.tdoa_m - h, self._toward_anchors(), self._sigma(b))

    def _toward_anchors(self) -> np.ndarray:
        """Each anchor's range gradient w.r.t. the tag's horizontal position (n x 2)."""
        assert self.x is not None
        to = self.world_anchors[:, :2] - self.x[:2]
        return np.asarray(-to / (np.linalg.norm(to, axis=1, keepdims=True) + 1e-9))

    @staticmethod
    def _sigma(b: _Batch) -> float:
        """An arrival's sigma: a TDoA's (the batch's median) over sqrt 2."""
        return float(np.sqrt(np.median(b.var_m2)) / np.sqrt(2.0))

    def _sharing(self, batch: _Batch) -> float:
        """n / (m - 1) over the tag's last `tdoa.coherence_s`, n TDoAs among m anchors."""
        t_end = float(batch.t_s.max())
        self.recent.append(
            (t_end, len(batch), frozenset(np.concatenate([batch.ia, batch.ib]).tolist()))
        )
        while self.recent and self.recent[0][0] < t_end - self.config.tdoa.coherence_s:
            self.recent.popleft()
        n = sum(count for _, count, _ in self.recent)
        anchors = frozenset().union(*(names for _, _, names in self.recent))
        return max(1.0, n / max(len(anchors) - 1, 1))

    def _predict(self, t: float) -> None:
        assert self.x is not None
        dt = max(t - self.t, 0.0)
        q = self.motion.q(float(np.linalg.norm(self.x[3:5])), t < self.turn_until)
        # F = [[I, dt I], [0, I]] applied blockwise; Q of white-noise acceleration
        P, x = self.P, self.x
        A, B, C = P[:3, :3], P[:3, 3:], P[3:, 3:]
        B_next = B + dt * C
        P_next = np.empty((6, 6))
        P_next[:3, :3] = A + dt * (B + B.T) + dt * dt * C + np.diag(q * dt**3 / 3.0)
        P_next[:3, 3:] = B_next + np.diag(q * dt**2 / 2.0)
        P_next[3:, :3] = P_next[:3, 3:].T
        P_next[3:, 3:] = C + np.diag(q * dt)
        self.x = np.concatenate([x[:3] + dt * x[3:], x[3:]])
        self.P, self.t = P_next, max(t, self.t)

    def _model(self, x: np.ndarray, b: _Batch) -> tuple[np.ndarray, np.ndarray]:
        """Predicted TDoAs and their Jacobian (n x 6) w.r.t. the state (`b.t_s` relative
        to the state's time)."""
        p = x[:3] + b.t_s[:, None] * x[3:]
        to_a, to_b = self.world_anchors[b.ia] - p, self.world_anchors[b.ib] - p
        dist_a = np.sqrt(np.einsum("ij,ij->i", to_a, to_a))[:, None] + 1e-9
        dist_b = np.sqrt(np.einsum("ij,ij->i", to_b, to_b))[:, None] + 1e-9
        g = to_a / dist_a - to_b / dist_b
        return (dist_b - dist_a)[:, 0], np.hstack([g, g * b.t_s[:, None]])

    def _gate(self, b: _Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Which TDoAs pass the innovation test, and the model at the prediction."""
        assert self.x is not None
        h, H = self._model(self.x, b)
        s = np.einsum("ij,jk,ik->i", H, self.P, H) + b.var_m2
        innovation = b.tdoa_m - h
        if self.noise is not None:
            self.noise.observe(self.t, innovation, s)
        kept = np.asarray(innovation**2 <= GATE_CHI2_1DOF * s)
        self._count("dropped: tdoa failing the innovation chi-square test", int((~kept).sum()))
        if self.check is not None:
            kept &= ~self._suspects(b, innovation)
        if kept.any() and self._turning(H[kept], innovation[kept], b.var_m2[kept]):
            if self.t >= self.turn_until:
                self._count("turns detected (innovation)", 1)
            self.turn_until = self.t + self.config.motion.turn_hold_s
        return kept, h, H

    def _suspects(self, b: _Batch, innovation: np.ndarray) -> np.ndarray:
        """The TDoAs with an anchor that seems off its survey (`anchor_check.py`), which
        watches every TDoA's innovation; each suspect warned of once."""
        assert self.check is not None
        fit = anchor_residuals(b.ia, b.ib, innovation, self._toward_anchors(), self._sigma(b))
        if fit is not None:
            self.check.observe(fit[0].tolist(), fit[1])
        if not self.check.suspects:
            return np.zeros(len(b), dtype=bool)
        bad = np.array(sorted(int(i) for i in self.check.suspects))  # type: ignore[call-overload]
        out = np.isin(b.ia, bad) | np.isin(b.ib, bad)
        self._count("dropped: tdoa with an anchor that seems off its survey", int(out.sum()))
        for i in bad.tolist():
            name = self.names[i]
            if not any(w.startswith(f"anchor '{name}': its arrivals") for w in self.warnings):
                self.warnings.append(self.check.describe(i, name) + f" (tag '{self.tag_id}')")
        return np.asarray(out)

    def _turning(self, H: np.ndarray, innovation: np.ndarray, var: np.ndarray) -> bool:
        """Whether the horizontal shift the batch's TDoAs alone ask for fails a chi-square
        test (2 dof, p = `TURN_P`) against the prediction's and the shift's covariance."""
        return shift_fails(H[:, 0], H[:, 1], innovation, var, self.P[:2, :2])

    def _iterated_update(
        self,
        b: _Batch,
        at_prior: tuple[np.ndarray, np.ndarray],
        shared: float = 1.0,
        ends: np.ndarray | None = None,
    ) -> np.ndarray:
        """Gauss-Newton on prior + Huber-weighted TDoAs (the iterated EKF), information form;
        the weights from each TDoA's own variance, its information divided by `shared` (the
        errors it shares with the tag's other TDoAs). Feeds the residuals after the update
        (linearised) to the persistence; returns the TDoAs' gradients w.r.t. the position at
        the last linearisation."""
        assert self.x is not None
        x_prior, info_prior = self.x, np.linalg.inv(self.P)
        x, info = x_prior.copy(), info_prior
        k = self.config.range.kernel_k
        sd = np.sqrt(b.var_m2)
        relinearize_m = self.config.online.relinearize_threshold
        r, H, step = b.tdoa_m, np.zeros((len(b), 6)), np.zeros(6)
        for i in range(ITERATIONS):
            if i > 0 and float(np.linalg.norm(step[:3])) < relinearize_m:
                break  # relinearising would move it less than the graph would bother to
            h, H = at_prior if i == 0 else self._model(x, b)
            r = b.tdoa_m - h
            z = np.abs(r) / sd
            w = huber_weights(z, k) if ends is None else huber_weights(z, k) * ends
            wd = w / (b.var_m2 * shared)
            info = info_prior + H.T @ (wd[:, None] * H)
            step = np.linalg.solve(info, info_prior @ (x_prior - x) + H.T @ (wd * r))
            x = x + step
        self.x, self.P = x, np.linalg.inv(info)
        self.persistence.observe(b.ia * 1_000_003 + b.ib, (r - H @ step) / (sd * np.sqrt(shared)))
        return np.asarray(H[:, :3])

    def _height_update(self) -> None:
        assert self.x is not None and self.z_m is not None
        z, sigma = self.z_m
        gain = self.P[:, 2] / (self.P[2, 2] + sigma**2)
        self.x = self.x + gain * (z - self.x[2])
        self.P = self.P - np.outer(gain, self.P[2, :])

    def _estimate(self, used: _Batch, grad: np.ndarray | None = None) -> Estimate:
        """The estimate, with the anchors of the TDoAs used and their GDOP (from their
        gradients `grad` where the update has them)."""
        assert self.x is not None
        p = self.x[:3]
        extra: dict[str, object] = {"coasted": True}  # none of its TDoAs went in
        if len(used):
            if grad is None:
                grad = tdoa_gradients(p, self.world_anchors[used.ia], self.world_anchors[used.ib])
            _, first = np.unique(used.ia * 1_000_003 + used.ib, return_index=True)
            value = gdop_of_gradients(
                grad[first], self.z_m is not None
            )  # one row per pair, as the graph
            heard = np.zeros(len(self.names), dtype=bool)
            heard[used.ia] = heard[used.ib] = True
            extra = {
                "anchors": sorted(self.names[i] for i in np.flatnonzero(heard)),
                "gdop": round(value, 2) if np.isfinite(value) else None,
            }
            limit = self.config.tdoa.max_gdop
            if limit is not None and not value <= limit:
                extra["poor_geometry"] = True
                self._count("estimates flagged: poor geometry (GDOP over tdoa.max_gdop)", 1)
        P = self.persistence.variance_factor() * 0.5 * (self.P + self.P.T)
        return Estimate(
            self.t, self.tag_id, vec3(p), mat3(P[:3, :3]), vec3(self.x[3:]), extra=extra
        )


def _after_a_gap(t_s: np.ndarray, gap_s: float) -> np.ndarray:
    """The records after the first silence longer than `gap_s` in an update's sorted times
    (`t_s` is sorted): one corrupt time far ahead must not make the tag re-enter there."""
    gaps = np.flatnonzero(np.diff(t_s) > gap_s)
    out = np.zeros(len(t_s), dtype=bool)
    if len(gaps):
        out[gaps[0] + 1 :] = True
    return out
