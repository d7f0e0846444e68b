"""Accuracy of estimates against ground truth, per class of node.

Truth is interpolated linearly at each estimate's time. A node is `tracked` at a truth time
if it has an estimate within `tolerance_s`; coverage is the share of truth times, between the
first and last time of the log, at which it is tracked.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fgloc.measurements import Estimate, Truth

COVERAGE_TOLERANCE_S = 0.5


@dataclass
class ClassStats:
    """Errors in metres: horizontal (xy) and 3-D; coverage in [0, 1]."""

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


@dataclass
class EvalResult:
    classes: list[ClassStats]
    errors_h: dict[str, np.ndarray] = field(default_factory=dict)  # per group, pooled

    def by_group(self) -> dict[str, ClassStats]:
        return {c.group: c for c in self.classes}


@dataclass
class _Track:
    t: np.ndarray
    xyz: np.ndarray
    group: str


def _tracks(truth: Iterable[Truth]) -> dict[str, _Track]:
    rows: dict[str, list[Truth]] = defaultdict(list)
    for rec in truth:
        rows[rec.id].append(rec)
    out = {}
    for node_id, recs in rows.items():
        recs.sort(key=lambda r: r.t)
        group = next((r.group for r in recs if r.group), None) or _guess_group(recs)
        out[node_id] = _Track(
            np.array([r.t for r in recs]), np.array([r.xyz for r in recs], float), group
        )
    return out


def _guess_group(recs: list[Truth]) -> str:
    """Without a `group` label: static or mobile, from how far the truth moves."""
    xyz = np.array([r.xyz for r in recs], float)
    return "mobile" if np.ptp(xyz[:, :2], axis=0).max() > 1.0 else "static"


def _truth_at(track: _Track, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, track.t, track.xyz[:, i]) for i in range(3)])


def evaluate(
    estimates: Iterable[Estimate],
    truth: Iterable[Truth],
    span: tuple[float, float] | None = None,
    tolerance_s: float = COVERAGE_TOLERANCE_S,
) -> EvalResult:
    """Per-group median, p75, p90 error (horizontal and 3-D) and coverage."""
    tracks = _tracks(truth)
    per_node: dict[str, list[Estimate]] = defaultdict(list)
    for est in estimates:
        if est.id in tracks:
            per_node[est.id].append(est)
    groups: dict[str, list[str]] = defaultdict(list)
    for node_id, track in tracks.items():
        groups[track.group].append(node_id)
    classes, errors_h = [], {}
    for group, node_ids in sorted(groups.items()):
        err_h, err_3, covered, total = [], [], 0, 0
        for node_id in node_ids:
            track, ests = tracks[node_id], per_node.get(node_id, [])
            times = np.array([e.t for e in ests])
            if ests:
                diff = np.array([e.xyz for e in ests]) - _truth_at(track, times)
                err_h.append(np.linalg.norm(diff[:, :2], axis=1))
                err_3.append(np.linalg.norm(diff, axis=1))
            c, n = _coverage(track, times, span, tolerance_s)
            covered, total = covered + c, total + n
        h = np.concatenate(err_h) if err_h else np.zeros(0)
        d3 = np.concatenate(err_3) if err_3 else np.zeros(0)
        errors_h[group] = h
        classes.append(
            ClassStats(
                group,
                len(node_ids),
                len(h),
                *_percentiles(h),
                *_percentiles(d3),
                covered / total if total else 0.0,
            )
        )
    return EvalResult(classes, errors_h)


def _percentiles(x: np.ndarray) -> tuple[float, float, float]:
    if not len(x):
        return (float("nan"),) * 3
    p50, p75, p90 = np.percentile(x, [50, 75, 90])
    return float(p50), float(p75), float(p90)


def _coverage(
    track: _Track, est_times: np.ndarray, span: tuple[float, float] | None, tol: float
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
    """A plain-text table: one row per class of node."""
    head = (
        f"{'class':<14}{'nodes':>6}{'n':>8}{'h_med':>8}{'h_p75':>8}{'h_p90':>8}"
        f"{'3d_med':>8}{'3d_p75':>8}{'3d_p90':>8}{'cover':>8}"
    )
    rows = [head, "-" * len(head)]
    for c in result.classes:
        rows.append(
            f"{c.group:<14}{c.nodes:>6}{c.estimates:>8}{c.h_median:>8.2f}{c.h_p75:>8.2f}"
            f"{c.h_p90:>8.2f}{c.d3_median:>8.2f}{c.d3_p75:>8.2f}{c.d3_p90:>8.2f}"
            f"{100 * c.coverage:>7.1f}%"
        )
    return "\n".join(rows)
