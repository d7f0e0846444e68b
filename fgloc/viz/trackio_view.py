"""The Rerun view of a tracking run (TrackIO, and PnPLoc's tags): what it logs each round into
the default layout (`fgloc.viz.trackio_layout`) that answers "where is everyone now, and why".

3-D view (`world`): one current estimate per node, labelled and coloured by class (hop, or
TDoA tag), with its 2-sigma ellipsoid; the anchors; trails and truth over the last
`TRAIL_S` (a time range that applies to those two entities only); this round's ranges,
anchors included, coloured by residual; estimate -> truth error lines. A legend view says
what every colour means. Plots, in tabs: per-link residual / sigma (clipped, the flagged
ranges as crosses) and robust weight, the count of flagged ranges per round; per node the
innovation, the time since it was last measured and the motion noise with the turn state;
the estimator's latency and the tags' GDOP. Entity paths: `fgloc.viz.style`.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import rerun as rr

from fgloc.core.records import Estimate, Truth
from fgloc.core.results import RangeResidual, RoundResult
from fgloc.viz import style
from fgloc.viz.base import Vec3
from fgloc.viz.columns import ColumnBuffer
from fgloc.viz.trackio_layout import LEGEND_COLUMN, LEGEND_ROWS

Marker = Literal["circle", "cross"]
STALE_S = 2.0  # a node not estimated for this long leaves the 3-D view
TRUTH_MATCH_S = 1.0  # an error line only where truth is this close in time
NODE_RADIUS_M = 0.15
TRAIL_RADIUS_M = 0.04
TRUTH_RADIUS_M = 0.05
TRUTH_BOX_M = 0.3  # half the side of the cube around a node's true position now
LINE_RADIUS_M = 0.02


class TrackioView:
    """Turns rounds into rows of a `ColumnBuffer`; `flush` sends them."""

    def __init__(self, rec: rr.RecordingStream, max_rows: int = 20_000) -> None:
        self.rec = rec
        self.buf = ColumnBuffer(rec, max_rows)
        self.anchors: dict[str, Vec3] = {}
        self._truth: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # id -> (t s, xyz m)
        self._styled: set[str] = set()  # plot entities whose series style is logged
        self.node_ids: set[str] = set()  # every node with a trail or truth
        self.new_nodes = False  # a node appeared since the blueprint was last sent
        self._first_xyz: dict[str, Vec3] = {}  # each node's first estimate, for the camera
        self._latest: dict[str, tuple[float, Vec3]] = {}  # node -> its shown estimate (t, xyz)
        self._tags: set[str] = set()  # nodes with TDoA lines

    # -- once ---------------------------------------------------------------------------

    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        self.anchors = dict(anchors)
        self._legend()
        self._static_styles()
        if anchors:
            self.rec.log(
                style.ANCHORS,
                rr.Points3D(
                    list(anchors.values()),
                    labels=list(anchors.keys()),
                    colors=style.ANCHOR.color,
                    class_ids=style.ANCHOR.class_id,
                    radii=0.25,
                ),
                static=True,
            )
        self._send_truth(truth)

    def _legend(self) -> None:
        """Every colour of the view with what it means, as labelled points in a grid."""
        items = [(c.label, c.color) for c in style.CLASSES]
        items.append((f"truth (last {style.TRAIL_S:g} s)", style.TRUTH))
        items.append(("error: estimate to truth", style.ERROR[:3]))
        bounds = ("< 1σ", "1-2σ", "2-3σ", "> 3σ")
        for (_, color), name in zip(style.RESIDUAL_BANDS, bounds, strict=True):
            items.append((f"range, residual {name}", color[:3]))
        items.append(("range gated (outlier)", style.GATED[:3]))
        xy = [
            (LEGEND_COLUMN * (k // LEGEND_ROWS), 1.0 * (k % LEGEND_ROWS)) for k in range(len(items))
        ]
        self.rec.log(
            style.LEGEND,
            rr.Points2D(
                xy,
                colors=[c for _, c in items],
                labels=[label for label, _ in items],
                radii=0.08,
                show_labels=True,
            ),
            static=True,
        )

    def _static_styles(self) -> None:
        rec = self.rec
        rec.log(
            f"{style.LATENCY}/estimator",
            rr.SeriesLines(colors=(120, 200, 255), names="estimator"),
            static=True,
        )
        rec.log(
            f"{style.LATENCY}/live",
            rr.SeriesLines(colors=(255, 170, 60), names="arrival to estimate"),
            static=True,
        )
        counts = {"gated": style.GATED, "nlos": style.FLAGGED, "downweighted": (250, 220, 60)}
        counts |= {"beyond_clip": (200, 200, 200)}
        for name, color in counts.items():
            rec.log(
                f"{style.FLAG_COUNTS}/{name}",
                rr.SeriesLines(colors=color[:3], names=name.replace("_", " ")),
                static=True,
            )

    def _send_truth(self, truth: Sequence[Truth]) -> None:
        """All truth at once, in columns, an entity per node."""
        per_node: dict[str, list[Truth]] = defaultdict(list)
        for rec in truth:
            per_node[rec.id].append(rec)
        for node_id, rows in per_node.items():
            rows.sort(key=lambda r: r.t)
            times = np.array([r.t for r in rows])
            xyz = np.array([r.xyz for r in rows], dtype=float)
            self._truth[node_id] = (times, xyz)
            self.node_ids.add(node_id)
            index = [rr.TimeColumn(style.TIMELINE, duration=times)]
            white = [style.TRUTH] * len(rows)
            self.rec.send_columns(
                f"{style.TRUTH_PATH}/{node_id}",
                indexes=index,
                columns=rr.Points3D.columns(
                    positions=xyz, colors=white, radii=[TRUTH_RADIUS_M] * len(rows)
                ),
            )
            self.rec.send_columns(  # where it is now: a wire cube, seen around the estimate
                f"{style.TRUTH_PATH}/{node_id}/now",
                indexes=index,
                columns=rr.Boxes3D.columns(
                    centers=xyz,
                    half_sizes=[(TRUTH_BOX_M, TRUTH_BOX_M, TRUTH_BOX_M)] * len(rows),
                    colors=white,
                    radii=[-1.0] * len(rows),  # lines one ui point wide
                ),
            )

    def eye(self) -> tuple[Vec3, Vec3] | None:
        """A camera on the nodes' truth, their first estimates and the anchors (position,
        look target), from the south-west and above, far enough to see them all; None
        without any."""
        points = [xyz for _, xyz in self._truth.values()] + [
            np.array(list(self.anchors.values()), dtype=float).reshape(-1, 3),
            np.array(list(self._first_xyz.values()), dtype=float).reshape(-1, 3),
        ]
        cloud = (
            np.concatenate([p for p in points if len(p)]) if any(len(p) for p in points) else None
        )
        if cloud is None:
            return None
        lo, hi = cloud.min(axis=0), cloud.max(axis=0)
        center = (lo + hi) / 2
        extent = max(float(np.max(hi - lo)), 5.0)
        eye = center + extent * np.array([-0.33, -0.62, 0.9])
        return (_vec(eye), _vec(center))

    # -- every round --------------------------------------------------------------------

    def update(self, result: RoundResult) -> None:
        t = result.t
        colors = {e.id: _class_of(e).color for e in result.estimates}
        for est in result.estimates:
            self._node(est)
        self._clear_stale(t)
        self._errors(t)
        positions = {n: xyz for n, (_, xyz) in self._latest.items()}
        self._ranges(t, result.residuals, positions | self.anchors)
        self._range_plots(t, result.residuals, colors)
        self._node_plots(t, result, colors)
        if result.latency_s > 0:  # a batch replay's rounds took no time of their own
            self.buf.scalar(f"{style.LATENCY}/estimator", t, 1000.0 * result.latency_s)

    def _node(self, est: Estimate) -> None:
        """A node's estimate, at its own time (the time estimates.jsonl gives it)."""
        t = est.t
        cls = _class_of(est)
        path = f"{style.NODES}/{est.id}"
        self._latest[est.id] = (t, est.xyz)
        if "gdop" in est.extra:
            self._tags.add(est.id)
        if est.id not in self.node_ids:
            self.node_ids.add(est.id)
            self.new_nodes = True
        self._first_xyz.setdefault(est.id, est.xyz)
        self.buf.add(
            f"{style.TRAILS}/{est.id}",
            rr.Points3D,
            t,
            positions=[est.xyz],
            colors=[cls.color],
            radii=[TRAIL_RADIUS_M],
        )
        self.buf.add(
            path,
            rr.Points3D,
            t,
            positions=[est.xyz],
            colors=[cls.color],
            class_ids=[cls.class_id],
            labels=[est.id],
            radii=[NODE_RADIUS_M],
        )
        if est.cov is not None:
            halves, quats = style.ellipsoid_axes(np.array([est.cov]))
            half, quat = halves[0], quats[0]
            self.buf.add(
                f"{path}/cov",
                rr.Ellipsoids3D,
                t,
                centers=[est.xyz],
                half_sizes=[half],
                quaternions=[quat],
                colors=[(*cls.color, 70)],
            )
        if "gdop" in est.extra:
            self._tdoa(t, est)

    def _clear_stale(self, t: float) -> None:
        """Nodes not estimated for `STALE_S` leave the view (an empty row)."""
        for node_id, (last, _) in list(self._latest.items()):
            if t - last > STALE_S:
                path = f"{style.NODES}/{node_id}"
                self.buf.add(
                    path, rr.Points3D, t, positions=[], colors=[], class_ids=[], labels=[],
                    radii=[],
                )  # fmt: skip
                self.buf.add(
                    f"{path}/cov", rr.Ellipsoids3D, t, centers=[], half_sizes=[],
                    quaternions=[], colors=[],
                )  # fmt: skip
                if node_id in self._tags:
                    self.buf.add(
                        f"{style.TDOA}/{node_id}", rr.LineStrips3D, t, strips=[], colors=[]
                    )
                del self._latest[node_id]

    def _errors(self, t: float) -> None:
        """Each shown estimate to the truth at the estimate's own time."""
        strips = []
        for node_id, (t_est, xyz) in self._latest.items():
            true = self._truth_at(node_id, t_est)
            if true is not None:
                strips.append([xyz, true])
        n = len(strips)
        self.buf.add(
            style.ERRORS, rr.LineStrips3D, t, strips=strips, colors=[style.ERROR] * n,
            radii=[LINE_RADIUS_M] * n,
        )  # fmt: skip

    def _truth_at(self, node_id: str, t: float) -> Vec3 | None:
        if node_id not in self._truth:
            return None
        times, xyz = self._truth[node_id]
        k = int(np.searchsorted(times, t))
        near = [i for i in (k - 1, k) if 0 <= i < len(times)]
        if not near or min(abs(times[i] - t) for i in near) > TRUTH_MATCH_S:
            return None
        p = [float(np.interp(t, times, xyz[:, axis])) for axis in range(3)]
        return (p[0], p[1], p[2])

    def _ranges(
        self, t: float, residuals: Sequence[RangeResidual], ends: Mapping[str, Vec3]
    ) -> None:
        """This round's ranges (anchors included) as lines, coloured by residual."""
        strips, colors = [], []
        for r in residuals:
            if r.a in ends and r.b in ends:
                strips.append([ends[r.a], ends[r.b]])
                colors.append(style.residual_color(_z(r), r.flag == "outlier"))
        radii = [LINE_RADIUS_M] * len(strips)
        self.buf.add(style.RANGES, rr.LineStrips3D, t, strips=strips, colors=colors, radii=radii)

    def _range_plots(
        self, t: float, residuals: Sequence[RangeResidual], colors: Mapping[str, style.Color]
    ) -> None:
        clip = style.RESIDUAL_CLIP
        counts = {"gated": 0, "nlos": 0, "downweighted": 0, "beyond_clip": 0}
        for r in residuals:
            link = style.link_name(r.a, r.b)
            z = _z(r)
            color = _link_color(r, colors)
            self._series(f"{style.RESIDUALS}/{link}", color, points=True)
            self.buf.scalar(f"{style.RESIDUALS}/{link}", t, float(np.clip(z, -clip, clip)))
            self._series(f"{style.WEIGHTS}/{link}", color, points=True)
            self.buf.scalar(f"{style.WEIGHTS}/{link}", t, r.weight)
            if r.flag:
                self._series(f"{style.RESIDUALS}/{link}/flagged", style.FLAGGED, marker="cross")
                self.buf.scalar(
                    f"{style.RESIDUALS}/{link}/flagged", t, float(np.clip(z, -clip, clip))
                )
                counts["gated" if r.flag == "outlier" else r.flag] += 1
            counts["beyond_clip"] += int(abs(z) > clip)
        for name, n in counts.items():
            self.buf.scalar(f"{style.FLAG_COUNTS}/{name}", t, n)

    def _node_plots(self, t: float, result: RoundResult, colors: Mapping[str, style.Color]) -> None:
        z2: dict[str, list[float]] = defaultdict(list)
        for r in result.residuals:
            if r.innovation_m is None or not r.innovation_sigma_m:
                continue
            for node_id in (r.a, r.b):
                if node_id not in self.anchors:
                    z2[node_id].append((r.innovation_m / r.innovation_sigma_m) ** 2)
        for node_id, values in z2.items():
            path = f"{style.INNOVATION}/{node_id}"
            self._series(path, colors.get(node_id, style.UNKNOWN.color))
            self.buf.scalar(path, t, float(np.sqrt(np.mean(values))))
        for node_id, d in result.diagnostics.items():
            color = colors.get(node_id, style.UNKNOWN.color)
            for path, value in (
                (f"{style.SINCE_MEASURED}/{node_id}", d.since_measured_s),
                (f"{style.MOTION}/{node_id}", float(np.log10(max(d.motion_q_xy, 1e-9)))),
                (f"{style.MOTION}/{node_id}/turn", float(d.turning)),
            ):
                self._series(path, color, marker="cross" if path.endswith("/turn") else None)
                self.buf.scalar(path, t, value)

    def _series(
        self, path: str, color: style.Color, points: bool = False, marker: Marker | None = None
    ) -> None:
        """A plot entity's colour and name, logged once (static): points (small circles, or
        `marker`s), or else a line."""
        if path in self._styled:
            return
        self._styled.add(path)
        parts = path.split("/")  # plots/<kind>/<link or node>[/flagged or /turn]
        name = " ".join(parts[2:])
        series: rr.SeriesLines | rr.SeriesPoints = rr.SeriesLines(
            colors=color, widths=1.0, names=name
        )
        if points or marker is not None:
            size = 1.5 if marker is None else 3.5
            series = rr.SeriesPoints(
                colors=color, markers=marker or "circle", marker_sizes=size, names=name
            )
        self.rec.log(path, series, static=True)

    def _tdoa(self, t: float, est: Estimate) -> None:
        """A TDoA tag's anchors as lines from it (red when flagged poor geometry) and its
        GDOP as a plot."""
        used = [self.anchors[a] for a in est.extra.get("anchors", ()) if a in self.anchors]
        poor = bool(est.extra.get("poor_geometry"))
        color = style.residual_color(9.0) if poor else (*style.ANCHOR.color, 90)
        self.buf.add(
            f"{style.TDOA}/{est.id}",
            rr.LineStrips3D,
            t,
            strips=[[est.xyz, p] for p in used],
            colors=[color] * len(used),
        )
        if est.extra["gdop"] is not None:
            self.buf.scalar(f"{style.GDOP}/{est.id}", t, float(est.extra["gdop"]))

    def flush(self) -> None:
        self.buf.flush()


def _vec(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def _class_of(est: Estimate) -> style.NodeClass:
    hop = est.extra.get("hop")
    return style.node_class(est.id, hop if isinstance(hop, int) else None, "gdop" in est.extra)


def _z(r: RangeResidual) -> float:
    """A range's residual in sigmas: after the solve, or its innovation when it was gated."""
    if r.flag == "outlier" and r.innovation_m is not None and r.innovation_sigma_m:
        return r.innovation_m / r.innovation_sigma_m
    return r.residual_m / r.sigma_m if r.sigma_m > 0 else 0.0


def _link_color(r: RangeResidual, colors: Mapping[str, style.Color]) -> style.Color:
    """A link's series colour: its node end's class (the non-UAV one if any)."""
    for node_id in sorted((r.a, r.b), key=lambda n: n.startswith("uav")):
        if node_id in colors:
            return colors[node_id]
    return style.ANCHOR.color
