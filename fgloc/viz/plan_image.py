"""The anchor-planning heat map as an RGB image (for a PNG and for Rerun).

North is up. Each floor cell shows the expected tag error on a log scale (viridis, `ERROR_LO_M`
dark to `ERROR_HI_M` bright yellow); cells where the TDoAs do not fix a tag are dark grey.
Where the next anchor may not go, the floor is dimmed (washed towards white); the feasible
cells are tinted bright green; off the floor is light grey. Walls are black lines, deployed
anchors orange discs, the candidate spot a white disc and the suggested move a blue line to a
blue disc.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fgloc.systems.pnploc.plan_map import PlanMap
from fgloc.viz.png import colormap
from fgloc.world.spaces import Point3, Space

ERROR_LO_M, ERROR_HI_M = 0.01, 1.0
UNCOVERED = (70, 70, 70)
OFF_FLOOR = (225, 225, 225)
FEASIBLE = (40, 255, 60)
DIM = 0.5  # share of white mixed into the floor where the next anchor may not go
ANCHOR = (230, 140, 20)
CANDIDATE = (255, 255, 255)
MOVE = (30, 90, 255)
Color = tuple[int, int, int]


def cell_colours(plan_map: PlanMap) -> np.ndarray:
    """One colour per cell (rows x columns x 3, uint8, row 0 the southmost)."""
    err = plan_map.error_m
    with np.errstate(divide="ignore", invalid="ignore"):
        log_err = np.log10(np.where(np.isfinite(err) & (err > 0), err, ERROR_HI_M))
    rgb = colormap(log_err, np.log10(ERROR_LO_M), np.log10(ERROR_HI_M)).astype(float)
    rgb[plan_map.inside & ~np.isfinite(err)] = UNCOVERED
    dim = plan_map.inside & ~plan_map.feasible
    rgb[dim] = (1 - DIM) * rgb[dim] + DIM * 255.0
    rgb[plan_map.feasible] = 0.35 * rgb[plan_map.feasible] + 0.65 * np.array(FEASIBLE)
    rgb[~plan_map.inside] = OFF_FLOOR
    return np.asarray(np.rint(rgb), dtype=np.uint8)


def plan_heatmap_rgb(
    space: Space,
    plan_map: PlanMap,
    anchors: Mapping[str, Point3],
    candidate: Point3 | None = None,
    target: Point3 | None = None,
    px_per_m: float = 10.0,
) -> np.ndarray:
    """The heat map image (module docstring), about `px_per_m` pixels a metre."""
    k = max(1, round(plan_map.cell_m * px_per_m))
    image = np.repeat(np.repeat(cell_colours(plan_map), k, axis=0), k, axis=1)[::-1].copy()
    canvas = _Canvas(image, plan_map, k / plan_map.cell_m)
    for w in space.walls:
        canvas.line((w.x1, w.y1), (w.x2, w.y2), (0, 0, 0), width_px=2)
    for p in anchors.values():
        canvas.disc(p, 5, (0, 0, 0))
        canvas.disc(p, 3.5, ANCHOR)
    if candidate is not None and target is not None:
        canvas.line(candidate[:2], target[:2], MOVE, width_px=2)
        canvas.disc(target, 4, MOVE)
    if candidate is not None:
        canvas.disc(candidate, 5, (0, 0, 0))
        canvas.disc(candidate, 3.5, CANDIDATE)
    return canvas.image


class _Canvas:
    """Drawing in world metres on the image (x east to the right, y north up)."""

    def __init__(self, image: np.ndarray, plan_map: PlanMap, px_per_m: float) -> None:
        self.image, self.px_per_m = image, px_per_m
        self.x0 = float(plan_map.xs[0]) - plan_map.cell_m / 2
        self.y0 = float(plan_map.ys[0]) - plan_map.cell_m / 2

    def _px(self, x: float, y: float) -> tuple[float, float]:
        """(column, row) of a world point, pixel centres at integer + 0.5."""
        return (x - self.x0) * self.px_per_m, self.image.shape[0] - (y - self.y0) * self.px_per_m

    def line(
        self, a: tuple[float, ...], b: tuple[float, ...], color: Color, width_px: int = 1
    ) -> None:
        (c0, r0), (c1, r1) = self._px(a[0], a[1]), self._px(b[0], b[1])
        n = max(2, int(2 * max(abs(c1 - c0), abs(r1 - r0))) + 1)
        cols, rows = np.linspace(c0, c1, n), np.linspace(r0, r1, n)
        for off in range(width_px):
            shift = off - (width_px - 1) / 2
            self._set(rows + shift, cols, color)
            self._set(rows, cols + shift, color)

    def disc(self, p: tuple[float, ...], radius_px: float, color: Color) -> None:
        c, r = self._px(p[0], p[1])
        rows, cols = np.ogrid[: self.image.shape[0], : self.image.shape[1]]
        mask = np.square(rows + 0.5 - r) + np.square(cols + 0.5 - c) <= radius_px**2
        self.image[mask] = color

    def _set(self, rows: np.ndarray, cols: np.ndarray, color: Color) -> None:
        r, c = np.floor(rows).astype(int), np.floor(cols).astype(int)
        ok = (r >= 0) & (r < self.image.shape[0]) & (c >= 0) & (c < self.image.shape[1])
        self.image[r[ok], c[ok]] = color
