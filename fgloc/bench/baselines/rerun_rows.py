"""The Rerun recording as fgloc wrote it before the v2 view (457aee4), kept as the baseline of
`fgloc bench rerun`: every round logged row by row (`rec.log` per entity per round), which
`rerun rrd stats` calls unoptimised. Only what a file recording of it holds: the estimates
with ellipsoids and trails, truth in columns, the ranges between estimated ends, the mean
residual per node. The 20-second window on the whole 3-D view is left out (it does not
change the file).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence

import numpy as np
import rerun as rr

from fgloc.core.records import Truth
from fgloc.core.results import RoundResult
from fgloc.viz.base import Vec3
from fgloc.viz.style import ellipsoid_axes

NODE_COLOR = (40, 200, 90)
TRUTH_COLOR = (150, 150, 150)
EDGE_COLOR = (255, 80, 80, 90)


class RowsVisualiser:
    """The old per-row recording, to a file."""

    def __init__(self, path: str) -> None:
        self.rec = rr.RecordingStream("fgloc", recording_id="fgloc-baseline")
        self.rec.save(path)

    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        if anchors:
            self.rec.log(
                "world/anchors",
                rr.Points3D(list(anchors.values()), labels=list(anchors.keys()), radii=0.25),
                static=True,
            )
        per_node: dict[str, list[Truth]] = defaultdict(list)
        for rec in truth:
            per_node[rec.id].append(rec)
        for node_id, rows in per_node.items():
            rows.sort(key=lambda r: r.t)
            self.rec.send_columns(
                f"world/truth/{node_id}",
                indexes=[rr.TimeColumn("time", duration=[r.t for r in rows])],
                columns=rr.Points3D.columns(
                    positions=[r.xyz for r in rows], colors=[TRUTH_COLOR] * len(rows)
                ),
            )

    def update(self, result: RoundResult) -> None:
        self.rec.set_time("time", duration=result.t)
        positions = {}
        for est in result.estimates:
            positions[est.id] = est.xyz
            self.rec.log(
                f"world/nodes/{est.id}", rr.Points3D([est.xyz], labels=[est.id], colors=NODE_COLOR)
            )
            self.rec.log(f"world/trails/{est.id}", rr.Points3D([est.xyz], radii=0.05))
            if est.cov is not None:
                halves, quats = ellipsoid_axes(np.array([est.cov]))
                half, quat = halves[0], quats[0]
                self.rec.log(
                    f"world/nodes/{est.id}/cov",
                    rr.Ellipsoids3D(
                        centers=[est.xyz], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)]
                    ),
                )
        strips = [
            [positions[r.a], positions[r.b]]
            for r in result.residuals
            if r.a in positions and r.b in positions
        ]
        self.rec.log("world/edges", rr.LineStrips3D(strips, colors=EDGE_COLOR, radii=0.02))
        per_node: dict[str, list[float]] = defaultdict(list)
        for r in result.residuals:
            for node_id in (r.a, r.b):
                per_node[node_id].append(r.residual_m)
        for node_id, values in per_node.items():
            self.rec.log(f"plots/residuals/{node_id}", rr.Scalars(float(np.mean(values))))

    def finish(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        self.rec.flush()
