"""The anchor-planning maps in Rerun: the heat map image in a 2-D view, and in a 3-D view the
floor's cells coloured the same way, the walls, the deployed anchors, the candidate spot and
its move; the advice as a text document.

Entity tree: `plan/heatmap` (image), `world/cells`, `world/walls`, `world/anchors`,
`world/candidate`, `world/move`, `advice` (all static). The recording goes where a
`RerunTarget` says, through `RerunVisualiser` (which owns the sinks), so this module only logs.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from fgloc.systems.pnploc.plan_map import PlanMap
from fgloc.viz.plan_image import ANCHOR, CANDIDATE, MOVE, cell_colours
from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser
from fgloc.world.spaces import Point3, Space

WALL_HEIGHT_M = 2.5


def plan_blueprint() -> rrb.Blueprint:
    """The heat map on the left, the 3-D floor in the middle, the advice on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="expected error and feasible region", origin="plan"),
            rrb.Spatial3DView(name="floor", origin="world"),
            rrb.TextDocumentView(name="advice", origin="advice"),
            column_shares=[3, 3, 2],
        ),
        collapse_panels=True,
    )


def show_plan(
    target: RerunTarget,
    space: Space,
    plan_map: PlanMap,
    anchors: Mapping[str, Point3],
    heatmap_rgb: np.ndarray,
    advice_text: str,
    candidate: Point3 | None = None,
    move_to: Point3 | None = None,
) -> None:
    """Log the maps and the advice to `target`; a `serve` target stays up until Ctrl-C."""
    viz = RerunVisualiser(target, recording_name="fgloc-plan", layout=plan_blueprint())
    try:
        rec = viz.rec
        rec.log("plan/heatmap", rr.Image(heatmap_rgb), static=True)
        _log_floor(rec, space, plan_map, anchors)
        if candidate is not None:
            rec.log(
                "world/candidate",
                rr.Points3D([candidate], colors=CANDIDATE, radii=0.4, labels=["candidate"]),
                static=True,
            )
        if candidate is not None and move_to is not None:
            vector = np.subtract(move_to, candidate)
            rec.log(
                "world/move", rr.Arrows3D(origins=[candidate], vectors=[vector], colors=MOVE),
                static=True,
            )  # fmt: skip
        rec.log("advice", rr.TextDocument(advice_text, media_type="text/markdown"), static=True)
        viz.finish()
    finally:
        viz.close()


def _log_floor(
    rec: rr.RecordingStream, space: Space, plan_map: PlanMap, anchors: Mapping[str, Point3]
) -> None:
    gx, gy = np.meshgrid(plan_map.xs, plan_map.ys)
    on = plan_map.inside
    cells = np.column_stack([gx[on], gy[on], np.zeros(int(on.sum()))])
    rec.log(
        "world/cells",
        rr.Points3D(cells, colors=cell_colours(plan_map)[on], radii=plan_map.cell_m / 2),
        static=True,
    )
    strips = [[[w.x1, w.y1, z], [w.x2, w.y2, z]] for w in space.walls for z in (0.0, WALL_HEIGHT_M)]
    rec.log("world/walls", rr.LineStrips3D(strips, colors=(20, 20, 20), radii=0.03), static=True)
    if anchors:
        rec.log(
            "world/anchors",
            rr.Points3D(list(anchors.values()), labels=list(anchors), colors=ANCHOR, radii=0.3),
            static=True,
        )
