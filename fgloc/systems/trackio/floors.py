"""Floor finding (TrackIO §3.5): every node's height and floor from one vertical sweep of the
UAV, with no `altitude` records, and those heights as `altitude` records for tracking on.

1. **The UAV's track.** The UAV (the node with `fix` records) is tracked online from its
   beacons and GPS alone; its estimates (height and its variance) are the other end of its
   ranges. The sweep is the UAV's hover at the log's start: until it leaves `HOVER_M` of
   where it hovered (or as given).
2. **Each node's height** from its ranges to the UAV in the sweep (`fgloc.systems.trackio.sweepfit`:
   one height and the distance to the UAV, standing still, or walking where standing still
   fails a chi-square test), from a start on every floor; each distinct minimum is a
   component of the height's posterior, weighed by its likelihood (exp(-cost)), a Gaussian
   of the fitted height and sigma. The UAV's own height variance is added: its error moves
   every range alike.
3. **The floor.** A node on floor k is at `floor_z_m[k] + h`, its device `h` above the slab,
   uniform in [`carry_lo_m`, `carry_hi_m`]. P(floor k) is the posterior mass of that band,
   normalised over the floors. A floor is declared when P >= `min_prob` (0.95), and only
   where the sweep passed the node's height: its fitted height at least a sigma inside the
   heights the UAV ranged it from. Otherwise the floor is undetermined and `reason` says
   why; the node is then tracked in full 3-D with no height of its own.

The heights go on as `altitude` records (`heights_from`), one a second from the sweep's
end, each with the fitted sigma times sqrt(records per `online.lag_s`), so that the online
window holds the fit's information once, not once per record; inside the log, only within
`HEIGHT_GAP_S` of a record, so that a gap in time (a last line at t = 1e12 s) costs no
heights; beyond its ends (a span the caller asks for), at most `MAX_BLIND_SPAN_S`.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2, norm

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Altitude, Anchor, Estimate, Fix, Range, Record, record_time
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import drive
from fgloc.systems.trackio.plugin import TrackioPlugin
from fgloc.systems.trackio.sweepfit import HeightFit, SweepRanges, fit_height

HOVER_M = 2.0
DISTINCT_M = 0.3  # minima of one node's fit closer than this are one
WALK_Q = 0.01  # m^2/s^3 on the distance to the UAV: a walker (the tracker's straight walk)
MIN_RANGES = 12
CHI2_STATIC_P = 1e-3  # a standing-still fit this unlikely: the node walks
ALTITUDE_HZ = 1.0
PASS_SIGMAS = 1.0  # the sweep passed a height: the UAV was a sigma beyond it either way
# the UAV's vertical q (m^2/s^3) in the sweep: bobbing 2 m every 4 s is 5 m/s^2 of
# acceleration, beyond the level flight's `motion.q_fixed_z` (tested: its height's errors
# then match its sigma, 0.5 m rms on typical)
SWEEP_Q_Z = 5.0
# heights go only where the log has records within this (s): a gap in the log (a logger
# stopped, a clock jump) is not heights for every second of it
HEIGHT_GAP_S = 10.0
# heights before the log's first or after its last record (or with no record times known):
# at most this (s)
MAX_BLIND_SPAN_S = 86_400.0


@dataclass(frozen=True)
class Building:
    """What the floor finder knows of the building: the floors' slab heights (m, world z,
    lowest first) and the band above its slab in which a device is carried (from the floor
    to above a helmet)."""

    floor_z_m: tuple[float, ...]
    carry_lo_m: float = 0.2
    carry_hi_m: float = 2.0

    def __post_init__(self) -> None:
        z = np.asarray(self.floor_z_m, float)
        if len(z) < 1 or not np.all(np.isfinite(z)) or np.any(np.diff(z) <= 0):
            raise ConfigError(
                f"floor heights must be increasing finite numbers, not {list(self.floor_z_m)}"
            )
        if not 0.0 <= self.carry_lo_m < self.carry_hi_m:
            raise ConfigError("the carry height band must be 0 <= low < high (m)")
        if np.any(np.diff(z) <= self.carry_hi_m - self.carry_lo_m):
            raise ConfigError("floors closer than the carry band: a height names no one floor")

    @classmethod
    def from_json(cls, path: Path) -> Building:
        """`floor_z_m` (and optionally `carry_lo_m`, `carry_hi_m`) from a JSON file, such as
        the `building.json` that `fgloc simulate sweep` writes."""
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            fields = {k: doc[k] for k in ("carry_lo_m", "carry_hi_m") if k in doc}
            return cls(tuple(float(z) for z in doc["floor_z_m"]), **fields)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not a building file with 'floor_z_m' ({exc})") from exc


@dataclass
class NodeFloor:
    """One node's result: the floor (index into `floor_z_m`) or None, its probability, the
    height and sigma, and why undetermined."""

    node_id: str
    floor: int | None
    prob: float
    z_m: float | None
    sigma_z_m: float | None
    probs: list[float] = field(default_factory=list)
    reason: str = ""
    fit: HeightFit | None = None
    via: str = "sweep"

    def document(self) -> dict[str, object]:
        return {
            "floor": None if self.floor is None else self.floor + 1,
            "state": "found" if self.floor is not None else "undetermined",
            "prob": round(self.prob, 4),
            "z_m": None if self.z_m is None else round(self.z_m, 3),
            "sigma_z_m": None if self.sigma_z_m is None else round(self.sigma_z_m, 3),
            "probs": [round(p, 4) for p in self.probs],
            "via": self.via,
            "reason": self.reason,
        }


@dataclass
class FloorReport:
    """The sweep's window and span, and every node's floor."""

    sweep_t: tuple[float, float]
    uav_z_span_m: tuple[float, float]
    nodes: dict[str, NodeFloor]
    building: Building
    uav_id: str | None = None
    # the log's times as spans with no gap longer than `HEIGHT_GAP_S` (not in the document)
    data_spans: tuple[tuple[float, float], ...] = ()

    def document(self) -> dict[str, object]:
        return {
            "sweep_t": [round(t, 3) for t in self.sweep_t],
            "uav_z_span_m": [round(z, 2) for z in self.uav_z_span_m],
            "floor_z_m": list(self.building.floor_z_m),
            "found": sum(n.floor is not None for n in self.nodes.values()),
            "undetermined": sum(n.floor is None for n in self.nodes.values()),
            "nodes": {k: v.document() for k, v in sorted(self.nodes.items())},
        }


def floor_probabilities(z_m: float, sigma_m: float, building: Building) -> np.ndarray:
    """P(floor k) for a height N(z_m, sigma_m^2) and a device uniform in the carry band
    above each slab, normalised over the floors (the mass between bands is nobody's)."""
    lo = np.asarray(building.floor_z_m) + building.carry_lo_m
    hi = np.asarray(building.floor_z_m) + building.carry_hi_m
    mass = norm.cdf((hi - z_m) / sigma_m) - norm.cdf((lo - z_m) / sigma_m)
    total = float(mass.sum())
    if total <= 1e-300:
        return np.zeros(len(lo))
    return np.asarray(mass / total)


def mixture_probabilities(fits: Sequence[HeightFit], building: Building) -> np.ndarray:
    """P(floor k) from several minima of one node's fit: each a Gaussian component weighed
    by its likelihood exp(-cost) (at the best fit's variance factor)."""
    scale = max(1.0, min(f.chi2_dof for f in fits))
    costs = np.array([f.cost for f in fits]) / scale
    w = np.exp(-(costs - costs.min()))
    probs = sum(
        wi * floor_probabilities(f.z_m, f.sigma_z_m, building)
        for wi, f in zip(w, fits, strict=True)
    )
    total = float(np.sum(probs))
    return np.asarray(probs) / total if total > 0 else np.zeros(len(building.floor_z_m))


@dataclass
class UavTrack:
    """The UAV's online estimates: times, positions and height variances, interpolated."""

    node_id: str
    t_s: np.ndarray
    world_p: np.ndarray
    var_m2: np.ndarray  # the variance along each axis (n x 3)

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.column_stack([np.interp(t_s, self.t_s, self.world_p[:, i]) for i in range(3)])
        v = np.column_stack([np.interp(t_s, self.t_s, self.var_m2[:, i]) for i in range(3)])
        return p, v


def track_reference(records: Sequence[Record], config: EstimatorConfig) -> list[UavTrack]:
    """Track every node with fixes (the UAV) from its fixes and its ranges to anchors, its
    vertical motion noise raised to `SWEEP_Q_Z` (the sweep is a vertical manoeuvre)."""
    anchors = {r.id for r in records if isinstance(r, Anchor)}
    fixed = {r.id for r in records if isinstance(r, Fix)}
    m = config.motion
    overrides = {n: m.overrides.get(n, (m.q_fixed_xy, SWEEP_Q_Z)) for n in sorted(fixed)}
    config = config.model_copy(update={"motion": m.model_copy(update={"overrides": overrides})})
    keep = [
        r
        for r in records
        if isinstance(r, Anchor | Fix)
        or (isinstance(r, Range) and {r.a, r.b} <= anchors | fixed and {r.a, r.b} & fixed)
    ]
    tracker = OnlineTracker(config, plugins=(TrackioPlugin,))  # anchors, fixes, ranges only
    rows: dict[str, list[Estimate]] = defaultdict(list)
    for _, result, _ in drive(tracker.update, keep, config.online.round_period_s):
        for est in result.estimates:
            if est.id in fixed:
                rows[est.id].append(est)
    return [_track(node_id, ests) for node_id, ests in sorted(rows.items()) if len(ests) > 1]


def _track(node_id: str, ests: list[Estimate]) -> UavTrack:
    ests = sorted(ests, key=lambda e: e.t)
    var = [np.diag(np.asarray(e.cov)) if e.cov is not None else np.full(3, 1.0) for e in ests]
    return UavTrack(
        node_id,
        np.array([e.t for e in ests]),
        np.array([e.xyz for e in ests]),
        np.array(var),
    )


def sweep_window(track: UavTrack) -> tuple[float, float]:
    """The sweep is the UAV's hover at the start: from its first estimate until its
    horizontal position (a 1 s running median) leaves `HOVER_M` of where it hovered (the
    median of its first `HOVER_M` seconds), or its last estimate."""
    t, xy = track.t_s, track.world_p[:, :2]
    smooth = np.array([np.median(xy[(t >= ti - 0.5) & (t <= ti + 0.5)], axis=0) for ti in t])
    centre = np.median(xy[t <= t[0] + HOVER_M], axis=0)
    away = np.flatnonzero(np.linalg.norm(smooth - centre, axis=1) > HOVER_M)
    end = int(away[0]) - 1 if len(away) else len(t) - 1
    return float(t[0]), float(t[max(end, 0)])


class FloorFinder:
    """Finds every node's floor from the records of a sweep (see the module's steps)."""

    def __init__(
        self, building: Building, config: EstimatorConfig | None = None, min_prob: float = 0.95
    ) -> None:
        if not 0.5 < min_prob < 1.0:
            raise ConfigError(f"min_prob must be in (0.5, 1), not {min_prob}")
        self.building, self.min_prob = building, min_prob
        self.config = config or EstimatorConfig()

    def find(
        self, records: Iterable[Record], sweep_t: tuple[float, float] | None = None
    ) -> FloorReport:
        """The floors of every node the log ranges, from the sweep's records."""
        records = list(records)
        tracks = track_reference(records, self.config)
        if not tracks:
            raise ConfigError(
                "no node with fix records (a UAV) to sweep: floor finding needs the UAV's "
                "own position from its GPS and beacons"
            )
        uav = max(tracks, key=lambda tr: len(tr.t_s))
        window = sweep_t or sweep_window(uav)
        in_sweep = uav.t_s[(uav.t_s >= window[0]) & (uav.t_s <= window[1])]
        heights = uav.at(in_sweep)[0][:, 2] if len(in_sweep) else uav.world_p[:, 2]
        span = (float(heights.min()), float(heights.max()))
        references = {tr.node_id for tr in tracks}
        ranges = _ranges_by_node(records, window, references, _anchor_ids(records))
        nodes = {
            node_id: self.node_floor(node_id, [r for r in rows if r[1] == uav.node_id], uav)
            for node_id, rows in sorted(ranges.items())
        }
        for node_id in _node_ids(records) - set(nodes) - references:
            nodes[node_id] = NodeFloor(
                node_id, None, 0.0, None, None, reason="not ranged in the sweep"
            )
        return FloorReport(
            window, span, nodes, self.building, uav.node_id, data_spans(records, HEIGHT_GAP_S)
        )

    def node_floor(
        self, node_id: str, rows: list[tuple[float, str, float, float]], uav: UavTrack
    ) -> NodeFloor:
        """One node's floor from its ranges to the UAV in the sweep, (t, UAV, range, sigma)."""
        if len(rows) < MIN_RANGES:
            return NodeFloor(
                node_id,
                None,
                0.0,
                None,
                None,
                reason=f"{len(rows)} ranges to the UAV in the sweep (needs {MIN_RANGES}): "
                "out of its reach",
            )
        t = np.array([r[0] for r in rows])
        c, var = uav.at(t)
        cfg = self.config
        # the frontend's range sigma (NLOS and multipath indoors), and the UAV's error that
        # is new at each range
        floor = np.maximum([r[3] for r in rows], cfg.range.sigma_floor_m)
        sigma = np.sqrt(floor**2 + cfg.range.extra_sigma_m**2 + cfg.init.other_sigma_m**2)
        data = SweepRanges(t, c, np.array([r[2] for r in rows]), sigma)
        common_var_z = float(np.median(var[:, 2]))  # the UAV's height error is every range's
        return self._decide(node_id, data, common_var_z)

    def _decide(self, node_id: str, data: SweepRanges, common_var_z: float) -> NodeFloor:
        fits = [_with_common(f, common_var_z) for f in self._fits(data)]
        if not fits:
            return NodeFloor(node_id, None, 0.0, None, None, reason="the ranges fit no height")
        best = min(fits, key=lambda f: f.cost)
        probs = mixture_probabilities(fits, self.building)
        k = int(np.argmax(probs))
        result = NodeFloor(
            node_id, None, float(probs[k]), best.z_m, best.sigma_z_m, [float(p) for p in probs]
        )
        result.fit = best
        lo, hi = float(data.world_c[:, 2].min()), float(data.world_c[:, 2].max())
        missed = _missed_by(best.z_m, best.sigma_z_m, lo, hi)
        if missed:
            result.reason = (
                f"the sweep did not pass its height: fitted {best.z_m:.1f} +- "
                f"{best.sigma_z_m:.1f} m, the UAV ranged it from {lo:.1f} to {hi:.1f} m; " + missed
            )
            return result
        if probs[k] < self.min_prob:
            result.reason = f"floor {k + 1} only at P = {probs[k]:.2f} (needs {self.min_prob:.2f})"
            return result
        result.floor = k
        return result

    def _fits(self, data: SweepRanges) -> list[HeightFit]:
        """One fit from each floor's carry height: standing still, or walking where standing
        still fails its chi-square test (p = `CHI2_STATIC_P`); distinct minima only."""
        out: list[HeightFit] = []
        dof = max(len(data) - 2, 1)
        limit = float(chi2.ppf(1 - CHI2_STATIC_P, dof) / dof)
        for z_k in self.building.floor_z_m:
            z = z_k + 0.5 * (self.building.carry_lo_m + self.building.carry_hi_m)
            fit = fit_height(data, z, None)
            if fit is None or fit.chi2_dof > limit:
                walk = fit_height(data, z if fit is None else fit.z_m, WALK_Q)
                fit = walk if walk is not None else fit
            if fit is not None and not any(abs(fit.z_m - f.z_m) < DISTINCT_M for f in out):
                out.append(fit)
        return out


def _missed_by(z_m: float, sigma_m: float, lo_m: float, hi_m: float) -> str:
    """ "" if the UAV's heights `lo_m`..`hi_m` pass the fitted height by `PASS_SIGMAS` sigmas
    either way, else the margin it needed and how much higher / lower to sweep."""
    margin = PASS_SIGMAS * sigma_m
    needs = []
    if z_m + margin > hi_m:
        up = _decimetres_up(z_m + margin - hi_m)
        needs.append(f"up to at least {hi_m + up:.1f} m ({up:.1f} m higher)")
    if z_m - margin < lo_m:
        down = _decimetres_up(lo_m - z_m + margin)
        needs.append(f"down to at most {lo_m - down:.1f} m ({down:.1f} m lower)")
    if not needs:
        return ""
    return (
        f"it must pass it by {PASS_SIGMAS:g} sigma ({margin:.1f} m) either way: "
        f"sweep {' and '.join(needs)}"
    )


def _decimetres_up(m: float) -> float:
    """`m` rounded up to the decimetre the messages print (never 0.0 for a miss)."""
    return max(float(np.ceil(m * 10.0 - 1e-9)), 1.0) / 10.0


def _with_common(fit: HeightFit, var_z: float) -> HeightFit:
    return replace(fit, sigma_z_m=float(np.sqrt(fit.sigma_z_m**2 + var_z)))


def _anchor_ids(records: Sequence[Record]) -> set[str]:
    return {r.id for r in records if isinstance(r, Anchor)}


def _node_ids(records: Sequence[Record]) -> set[str]:
    out: set[str] = set()
    for r in records:
        if isinstance(r, Range):
            out |= {r.a, r.b}
    return out - _anchor_ids(records)


def _ranges_by_node(
    records: Sequence[Record], window: tuple[float, float], references: set[str], anchors: set[str]
) -> dict[str, list[tuple[float, str, float, float]]]:
    """Each node's ranges in the sweep window: (t, other end, range, sigma)."""
    out: dict[str, list[tuple[float, str, float, float]]] = defaultdict(list)
    for r in records:
        if not isinstance(r, Range) or not window[0] <= r.t <= window[1]:
            continue
        for me, other in ((r.a, r.b), (r.b, r.a)):
            if me in references or me in anchors or other in anchors:
                continue
            out[me].append((r.t, other, r.range, float(r.sigma or 0.1)))
    return out


def data_spans(records: Iterable[Record], gap_s: float) -> tuple[tuple[float, float], ...]:
    """The records' times as (first, last) spans, split where no record is within `gap_s`."""
    times = sorted(t for r in records if (t := record_time(r)) is not None and np.isfinite(t))
    spans: list[tuple[float, float]] = []
    for t in times:
        if spans and t - spans[-1][1] <= gap_s:
            spans[-1] = (spans[-1][0], t)
        else:
            spans.append((t, t))
    return tuple(spans)


def heights_from(
    report: FloorReport, t_from: float, t_to: float, config: EstimatorConfig
) -> list[Altitude]:
    """`altitude` records of every node whose floor was found: its fitted height, one a
    second from `t_from` to `t_to` (where the log has a record within `HEIGHT_GAP_S`), each
    with the fit's sigma times sqrt(records per `online.lag_s`) so that the tracker's window
    holds the fit's information once. A ConfigError for more than `MAX_BLIND_SPAN_S` before
    the log's first or after its last record (all of it, when the report knows no times)."""
    per_window = max(1.0, ALTITUDE_HZ * config.online.lag_s)
    times = _height_times(report.data_spans, t_from, t_to)
    out = []
    for node in report.nodes.values():
        if node.floor is None or node.z_m is None or node.sigma_z_m is None:
            continue
        sigma = node.sigma_z_m * float(np.sqrt(per_window))
        for t in times:
            out.append(Altitude(float(t), node.node_id, round(node.z_m, 3), round(sigma, 3)))
    return sorted(out, key=lambda a: a.t)


def _height_times(spans: Sequence[tuple[float, float]], t_from: float, t_to: float) -> np.ndarray:
    """The times of `np.arange(t_from, t_to, 1 / ALTITUDE_HZ)` (the same floats) that lie
    within `HEIGHT_GAP_S` of a span of the log, or before its first or after its last record
    (a span the caller asked for: at most `MAX_BLIND_SPAN_S`), without making the others."""
    step = 1.0 / ALTITUDE_HZ
    n = max(int(np.ceil((t_to - t_from) / step)), 0) if t_to > t_from else 0
    first = spans[0][0] if spans else t_to
    last = spans[-1][1] if spans else t_to
    blind = max(min(first, t_to) - t_from, 0.0) + max(t_to - max(last, t_from), 0.0)
    if blind > MAX_BLIND_SPAN_S:
        raise ConfigError(
            f"heights over {blind:.3g} s of [{t_from:.3f}, {t_to:.3f}] s with no record "
            f"times to say where the log has data (at most {MAX_BLIND_SPAN_S:g} s)"
        )
    spans = [(t_from, first), *spans, (last, t_to)]
    ranges: list[tuple[int, int]] = []
    for lo, hi in spans:
        i_lo = max(0, int(np.floor((lo - HEIGHT_GAP_S - t_from) / step)))
        i_hi = min(n, int(np.ceil((hi + HEIGHT_GAP_S - t_from) / step)) + 1)
        if i_lo >= i_hi:
            continue
        if ranges and i_lo <= ranges[-1][1]:
            ranges[-1] = (ranges[-1][0], max(ranges[-1][1], i_hi))
        else:
            ranges.append((i_lo, i_hi))
    if not ranges:
        return np.zeros(0)
    # np.arange's own floats: start + i * ((start + step) - start)
    delta = (t_from + step) - t_from
    index = np.concatenate([np.arange(a, b, dtype=float) for a, b in ranges])
    out = t_from + index * delta
    out[index == 0] = t_from
    return out


def with_heights(records: Iterable[Record], heights: Sequence[Altitude]) -> Iterator[Record]:
    """`records` with `heights` merged in: each height just before the first record later
    than it (the log's order is arrival order, up to 1 s late; heights are never late)."""
    pending = sorted(heights, key=lambda a: a.t)
    i = 0
    for rec in records:
        t = record_time(rec)
        while t is not None and i < len(pending) and pending[i].t < t:
            yield pending[i]
            i += 1
        yield rec
    yield from pending[i:]


def with_floor(estimate: Estimate, report: FloorReport) -> Estimate:
    """The estimate with its node's floor as optional fields: `floor` (1 = the lowest of
    the building's floors; null when undetermined) and `floor_prob`."""
    node = report.nodes.get(estimate.id)
    if node is None:
        return estimate
    extra = dict(estimate.extra)
    extra["floor"] = None if node.floor is None else node.floor + 1
    extra["floor_prob"] = round(node.prob, 4)
    return replace(estimate, extra=extra)
