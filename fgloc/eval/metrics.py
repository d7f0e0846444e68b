"""Accuracy and consistency of estimates against ground truth, per class of node.

Truth is interpolated linearly at each estimate's time. A node is `tracked` at a truth time
if it has an estimate within `tolerance_s`; coverage is the share of truth times, between the
first and last time of the log, at which it is tracked.

Consistency asks whether an estimate's covariance P covers its error e: the NEES e'P^-1 e,
horizontal (x, y block of P; chi-square with 2 degrees of freedom, mean 2) and 3-D (3 dof,
mean 3), and the share of truths inside the 95 % ellipse (NEES below 5.991, resp. 7.815).
An honest estimator gets about 95 % and a mean NEES near 2 (3); an overconfident one less
and more. Estimates without a usable `cov` (absent, not finite, not positive definite) are
left out of these numbers and counted. Anchors (`anchors`: the ids of `anchor` records) are
not estimated: their truth is left out of every class and of coverage, and counted.

Heading: where an estimate has an orientation (`rpy`, else `yaw`) and its node's truth has a
`yaw` (interpolated along the shorter arc), the absolute heading error, median and p90 in
degrees per class. Estimates of nodes that have no truth at all are skipped and counted.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.records import Estimate, Mat3, Truth

COVERAGE_TOLERANCE_S = 0.5
CHI2_95 = {2: 5.991464547107979, 3: 7.814727903251178}  # 95 % quantiles of chi-square


@dataclass
class ClassStats:
    """Errors in metres: horizontal (xy) and 3-D; coverage and shares in [0, 1].

    `with_cov` estimates enter the consistency numbers (`in95_*`, mean `nees_*`), `no_cov`
    were left out of them for want of a usable covariance."""

    group: str
    nodes: int
    estimates: int
    h_median: float
    h_p75: float
    h_p90: float
    d3_median: float
    d3_p75: float
    d3_p90: float
    coverage: float
    h_rmse: float = float("nan")
    d3_rmse: float = float("nan")
    with_cov: int = 0
    no_cov: int = 0
    in95_h: float = float("nan")
    nees_h: float = float("nan")
    in95_3d: float = float("nan")
    nees_3d: float = float("nan")
    heading_n: int = 0
    heading_median_deg: float = float("nan")
    heading_p90_deg: float = float("nan")


@dataclass
class EvalResult:
    """Per-class numbers, and per group the pooled horizontal errors and NEES values."""

    classes: list[ClassStats]
    errors_h: dict[str, np.ndarray] = field(default_factory=dict)  # per group, pooled
    nees_h: dict[str, np.ndarray] = field(default_factory=dict)  # estimates with a cov only
    nees_3d: dict[str, np.ndarray] = field(default_factory=dict)
    no_truth: int = 0  # estimates skipped: their node has no truth
    no_truth_nodes: int = 0
    anchors_left_out: int = 0  # nodes with truth left out: anchors, not estimated

    def by_group(self) -> dict[str, ClassStats]:
        return {c.group: c for c in self.classes}


@dataclass
class TruthTrack:
    """One node's truth in time order, with its class; the times that carry a `yaw`, and
    those yaws unwrapped (empty where the truth has no heading)."""

    t: np.ndarray
    xyz: np.ndarray
    group: str
    yaw_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def at(self, t: np.ndarray) -> np.ndarray:
        """Positions (n x 3) at times `t`, linearly interpolated, held at the ends."""
        return np.column_stack([np.interp(t, self.t, self.xyz[:, i]) for i in range(3)])

    def yaw_at(self, t: np.ndarray) -> np.ndarray:
        """Headings at times `t` (radians, not wrapped); NaN where the truth has none."""
        if not len(self.yaw):
            return np.full(len(t), np.nan)
        return np.interp(t, self.yaw_t, self.yaw)


def truth_tracks(truth: Iterable[Truth]) -> dict[str, TruthTrack]:
    """Per node id, its truth track; the class is the records' `group` or guessed."""
    rows: dict[str, list[Truth]] = defaultdict(list)
    for rec in truth:
        rows[rec.id].append(rec)
    out = {}
    for node_id, recs in rows.items():
        recs.sort(key=lambda r: r.t)
        group = next((r.group for r in recs if r.group), None) or _guess_group(recs)
        with_yaw = [r for r in recs if r.yaw is not None]
        out[node_id] = TruthTrack(
            np.array([r.t for r in recs]),
            np.array([r.xyz for r in recs], float),
            group,
            np.array([r.t for r in with_yaw], float),
            np.unwrap(np.array([r.yaw for r in with_yaw], float)),
        )
    return out


def _guess_group(recs: list[Truth]) -> str:
    """Without a `group` label: static or mobile, from how far the truth moves."""
    xyz = np.array([r.xyz for r in recs], float)
    return "mobile" if np.ptp(xyz[:, :2], axis=0).max() > 1.0 else "static"


def evaluate(
    estimates: Iterable[Estimate],
    truth: Iterable[Truth],
    span: tuple[float, float] | None = None,
    tolerance_s: float = COVERAGE_TOLERANCE_S,
    anchors: Collection[str] = (),
) -> EvalResult:
    """Per-group median, p75, p90 and RMS error (horizontal and 3-D), coverage, and the
    consistency of the estimates' covariances; the `anchors` left out (module docstring)."""
    tracks = truth_tracks(truth)
    left_out = [n for n in tracks if n in anchors]
    for node_id in left_out:
        del tracks[node_id]
    per_node: dict[str, list[Estimate]] = defaultdict(list)
    no_truth: Counter[str] = Counter()
    for est in estimates:
        if est.id in anchors:
            continue
        if est.id in tracks:
            per_node[est.id].append(est)
        else:
            no_truth[est.id] += 1
    groups: dict[str, list[str]] = defaultdict(list)
    for node_id, track in tracks.items():
        groups[track.group].append(node_id)
    result = EvalResult([], no_truth=no_truth.total(), no_truth_nodes=len(no_truth))
    result.anchors_left_out = len(left_out)
    for group, node_ids in sorted(groups.items()):
        pairs = [(tracks[n], per_node.get(n, [])) for n in node_ids]
        diff, covs = _errors(pairs)
        h, d3 = np.linalg.norm(diff[:, :2], axis=1), np.linalg.norm(diff, axis=1)
        nees_h, nees_3d, missing = _nees(diff, covs)
        heading = np.degrees(_heading_errors(pairs))
        covered, total = 0, 0
        for track, ests in pairs:
            c, n = _coverage(track, np.array([e.t for e in ests]), span, tolerance_s)
            covered, total = covered + c, total + n
        result.errors_h[group], result.nees_h[group], result.nees_3d[group] = h, nees_h, nees_3d
        result.classes.append(
            ClassStats(
                group,
                len(node_ids),
                len(h),
                *_percentiles(h),
                *_percentiles(d3),
                covered / total if total else 0.0,
                h_rmse=_rms(h),
                d3_rmse=_rms(d3),
                with_cov=len(nees_h),
                no_cov=missing,
                in95_h=_share_below(nees_h, CHI2_95[2]),
                nees_h=_mean(nees_h),
                in95_3d=_share_below(nees_3d, CHI2_95[3]),
                nees_3d=_mean(nees_3d),
                heading_n=len(heading),
                heading_median_deg=_percentiles(heading)[0],
                heading_p90_deg=_percentiles(heading)[2],
            )
        )
    return result


def _errors(
    pairs: list[tuple[TruthTrack, list[Estimate]]],
) -> tuple[np.ndarray, list[Mat3 | None]]:
    """Estimate minus truth (n x 3) over all pairs, and each estimate's covariance."""
    diffs, covs = [np.zeros((0, 3))], []
    for track, ests in pairs:
        if ests:
            xyz = np.array([e.xyz for e in ests], float)
            diffs.append(xyz - track.at(np.array([e.t for e in ests])))
            covs += [e.cov for e in ests]
    return np.concatenate(diffs), covs


def _heading_errors(pairs: list[tuple[TruthTrack, list[Estimate]]]) -> np.ndarray:
    """Absolute heading errors (radians, in [0, pi]) of the estimates that have an orientation,
    against truths that have a yaw."""
    out = [np.zeros(0)]
    for track, ests in pairs:
        oriented = [e for e in ests if e.rpy is not None or e.yaw is not None]
        if oriented and len(track.yaw):
            yaw = np.array([e.rpy[2] if e.rpy is not None else e.yaw for e in oriented], float)
            d = yaw - track.yaw_at(np.array([e.t for e in oriented]))
            out.append(np.abs((d + np.pi) % (2 * np.pi) - np.pi))
    errors = np.concatenate(out)
    return errors[np.isfinite(errors)]


def _nees(diff: np.ndarray, covs: list[Mat3 | None]) -> tuple[np.ndarray, np.ndarray, int]:
    """Horizontal and 3-D NEES of the errors whose covariance is usable; how many were not."""
    rows = [i for i, c in enumerate(covs) if c is not None]
    P = np.array([covs[i] for i in rows], float).reshape(-1, 3, 3)
    e = diff[rows]
    ok = np.isfinite(P).all(axis=(1, 2))
    ok[ok] = np.linalg.eigvalsh(P[ok]).min(axis=1) > 0
    P, e = P[ok], e[ok]
    n3 = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
    eh = e[:, :2]
    nh = np.einsum("ni,ni->n", eh, np.linalg.solve(P[:, :2, :2], eh[..., None])[..., 0])
    return nh, n3, len(covs) - int(ok.sum())


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _share_below(x: np.ndarray, limit: float) -> float:
    return float(np.mean(x <= limit)) if len(x) else float("nan")


def _percentiles(x: np.ndarray) -> tuple[float, float, float]:
    if not len(x):
        return (float("nan"),) * 3
    p50, p75, p90 = np.percentile(x, [50, 75, 90])
    return float(p50), float(p75), float(p90)


def _coverage(
    track: TruthTrack, est_times: np.ndarray, span: tuple[float, float] | None, tol: float
) -> tuple[int, int]:
    t = track.t
    if span is not None:
        t = t[(t >= span[0]) & (t <= span[1])]
    if not len(t):
        return 0, 0
    if not len(est_times):
        return 0, len(t)
    est_sorted = np.sort(est_times)
    idx = np.clip(np.searchsorted(est_sorted, t), 1, len(est_sorted) - 1)
    nearest = np.minimum(np.abs(est_sorted[idx] - t), np.abs(est_sorted[idx - 1] - t))
    if len(est_sorted) == 1:
        nearest = np.abs(est_sorted[0] - t)
    return int((nearest <= tol).sum()), len(t)


def format_table(result: EvalResult) -> str:
    """Plain-text tables: error and coverage per class of node, then covariance consistency."""
    head = (
        f"{'class':<14}{'nodes':>6}{'n':>8}{'h_med':>8}{'h_p75':>8}{'h_p90':>8}{'h_rmse':>8}"
        f"{'3d_med':>8}{'3d_p75':>8}{'3d_p90':>8}{'cover':>8}"
    )
    rows = [head, "-" * len(head)]
    for c in result.classes:
        rows.append(
            f"{c.group:<14}{c.nodes:>6}{c.estimates:>8}{c.h_median:>8.2f}{c.h_p75:>8.2f}"
            f"{c.h_p90:>8.2f}{c.h_rmse:>8.2f}{c.d3_median:>8.2f}{c.d3_p75:>8.2f}"
            f"{c.d3_p90:>8.2f}{100 * c.coverage:>7.1f}%"
        )
    head = (
        f"{'consistency':<14}{'cov':>8}{'no cov':>8}{'in95 h':>9}{'NEES h':>8}"
        f"{'in95 3d':>9}{'NEES 3d':>9}   (95 %; NEES 2 and 3 if honest)"
    )
    rows += ["", head, "-" * len(head)]
    for c in result.classes:
        rows.append(
            f"{c.group:<14}{c.with_cov:>8}{c.no_cov:>8}{_pct(c.in95_h):>9}{_num(c.nees_h):>8}"
            f"{_pct(c.in95_3d):>9}{_num(c.nees_3d):>9}"
        )
    rows += _heading_rows(result)
    if result.no_truth:
        n, ids = result.no_truth, result.no_truth_nodes
        rows += ["", f"skipped, no truth for their node: {n} estimates ({ids} node ids)"]
    if result.anchors_left_out:
        n = result.anchors_left_out
        rows += ["", f"left out, anchors (not estimated, not counted in coverage): {n} nodes"]
    return "\n".join(rows)


def _heading_rows(result: EvalResult) -> list[str]:
    """The heading table, where any class has estimates with an orientation and truth yaw."""
    if not any(c.heading_n for c in result.classes):
        return []
    head = f"{'heading':<14}{'n':>8}{'med deg':>9}{'p90 deg':>9}"
    rows = ["", head, "-" * len(head)]
    for c in result.classes:
        rows.append(
            f"{c.group:<14}{c.heading_n:>8}{_num(c.heading_median_deg):>9}"
            f"{_num(c.heading_p90_deg):>9}"
        )
    return rows


def _pct(share: float) -> str:
    return "-" if np.isnan(share) else f"{100 * share:.1f}%"


def _num(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.2f}"
