"""The default Rerun layout of a tracking run (TrackIO, and PnPLoc's tags): the blueprint that
answers "where is everyone now, and why".

The 3-D world (latest-at everywhere, but each node's trail and truth over the last `TRAIL_S`)
and the legend on the left; the plots in tabs on the right: ranges (per-link residual / sigma,
robust weight, flagged ranges per round), nodes (innovation, time since last measured, motion
noise with the turn state) and run (latency, live links, the tags' GDOP), each over the last
`PLOT_WINDOW_S` around the cursor. What each round logs into it: `fgloc.viz.trackio_view`.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from fgloc.viz import style
from fgloc.viz.base import Vec3

LEGEND_ROWS = 4
LEGEND_COLUMN = 10.0  # legend units between its columns
PLOT_WINDOW_S = 30.0  # the plots show this long before the cursor (and a third after)


def trail_window() -> rrb.VisibleTimeRanges:
    """The last `TRAIL_S` seconds before the cursor: what trails and truth show."""
    return rrb.VisibleTimeRanges(
        rrb.VisibleTimeRange(
            style.TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-style.TRAIL_S),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    )


def world_view(
    node_ids: Sequence[str] = (),
    contents: Sequence[str] | None = None,
    grid: bool = True,
    eye: tuple[Vec3, Vec3] | None = None,
) -> rrb.Spatial3DView:
    """The 3-D view: latest-at everywhere (one estimate per node) except each node's trail
    and truth, which show the last `TRAIL_S` (a time range set on each such entity: Rerun
    does not pass an override on to an entity's children). `contents` and `grid` narrow
    the view for the render test; `eye`: (camera position, look target), m."""
    window = trail_window()
    overrides = {f"{style.TRAILS}/{n}": window for n in node_ids}
    overrides |= {f"{style.TRUTH_PATH}/{n}": window for n in node_ids}
    eye_controls = (
        rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=(0.0, 0.0, 1.0))
        if eye is not None
        else None
    )
    return rrb.Spatial3DView(
        name=f"world now (trails, truth: last {style.TRAIL_S:g} s)",
        origin="world",
        contents=list(contents) if contents is not None else "$origin/**",
        overrides=overrides,  # type: ignore[arg-type]
        line_grid=rrb.LineGrid3D(visible=grid),
        eye_controls=eye_controls,
    )


def blueprint(node_ids: Sequence[str] = (), eye: tuple[Vec3, Vec3] | None = None) -> rrb.Blueprint:
    """The default layout: the 3-D world and the legend on the left, the plots in tabs on
    the right (the last `PLOT_WINDOW_S` around the cursor); the entity tree open, the time
    panel paused at the start."""
    legend = rrb.Spatial2DView(
        name="legend",
        origin=style.LEGEND,
        visual_bounds=rrb.VisualBounds2D(
            x_range=(-0.65 * LEGEND_COLUMN, 3.6 * LEGEND_COLUMN), y_range=(-0.8, LEGEND_ROWS)
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world_view(node_ids, eye=eye), legend, row_shares=[4, 1]),
            rrb.Tabs(_range_plots(), _node_plots(), _run_plots(), active_tab=0),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=style.TIMELINE, play_state="paused"),
    )


def _plot(
    name: str, origin: str, y_range: tuple[float, float] | None = None, legend: bool = False
) -> rrb.View:
    axis = rrb.ScalarAxis(range=y_range, zoom_lock=False) if y_range is not None else None
    window = rrb.VisibleTimeRange(
        style.TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-PLOT_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative(seconds=PLOT_WINDOW_S / 3),
    )
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        axis_y=axis,
        plot_legend=rrb.PlotLegend(visible=legend),
        time_ranges=window,
    )


def _range_plots() -> rrb.Container:
    clip = style.RESIDUAL_CLIP
    return rrb.Vertical(
        _plot(f"range residual / sigma, per link (clipped at ±{clip:g})", style.RESIDUALS,
              (-clip, clip)),
        _plot("robust weight, per link", style.WEIGHTS, (0.0, 1.05)),
        _plot("ranges flagged per round", style.FLAG_COUNTS, legend=True),
        name="ranges",
    )  # fmt: skip


def _node_plots() -> rrb.Container:
    return rrb.Vertical(
        _plot("innovation / sigma, RMS per node", style.INNOVATION, (0.0, style.RESIDUAL_CLIP)),
        _plot("since last measured, s (coverage gaps)", style.SINCE_MEASURED),
        _plot(
            "motion noise, log10 q (q in m²/s³); crosses at 1: turning", style.MOTION, (-4.5, 1.5)
        ),
        name="nodes",
    )


def _run_plots() -> rrb.Container:
    return rrb.Vertical(
        _plot(
            "latency per round, ms (estimator; live: arrival to estimate)",
            style.LATENCY,
            legend=True,
        ),
        _plot("live links: reconnects, gaps (s), bad frames", style.LINKS, legend=True),
        _plot("TDoA tags: GDOP", style.GDOP),
        name="run",
    )
