"""Region records as geometry: where a node may be, and how likely a Gaussian fit is there.

A `region` record (an extension of the log format) is a prism: a simple polygon in the
horizontal plane between two optional heights, that the nodes it applies to are inside
(`inside: true`, a building's footprint) or outside (`inside: false`). The tracker asks one
question of it: under a candidate fit N(p, P), what is the probability that the node is where
the regions allow? A candidate whose probability is below `REGION_ALPHA` (2.5 %: the fit's
95 % region lies beyond the boundary) is ruled out.

The probability is computed along the nearest boundary: the horizontal signed distance d of
p to the polygon (positive inside) over the fit's sigma along that edge's normal,
Phi(d / sigma_n), times the same for each height limit (independent, a prism's walls and
floor being perpendicular). It is exact for a half-plane and a fair approximation wherever
the fit's ellipse is small against the polygon (an entering fit's is a few metres).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from fgloc.core.records import Region

REGION_ALPHA = 0.025  # a candidate less likely than this to be in the allowed region is out
MIN_SIGMA_M = 1e-3  # a fit with no spread along a normal still has this much


@dataclass(frozen=True)
class RegionPrism:
    """One region record as arrays: `world_xy` (n x 2, counter-clockwise), heights, sense."""

    name: str
    world_xy: np.ndarray
    z_min: float | None
    z_max: float | None
    inside: bool
    applies_to: frozenset[str] | None

    @classmethod
    def of(cls, record: Region, index: int) -> RegionPrism:
        """The prism of a parsed record (`index`: its place among the log's regions, a name
        where the record has no `id`)."""
        xy = np.asarray(record.polygon, float)
        if _signed_area(xy) < 0:
            xy = xy[::-1]
        applies = frozenset(record.applies_to) if record.applies_to is not None else None
        name = record.id or f"region {index + 1}"
        return cls(name, xy, record.z_min, record.z_max, record.inside, applies)

    def applies(self, node_id: str) -> bool:
        return self.applies_to is None or node_id in self.applies_to

    def p_allowed(self, world_p: np.ndarray, cov: np.ndarray) -> float:
        """Probability that a node at N(world_p, cov[:3, :3]) is where this region allows."""
        p_in = self.p_inside(world_p, cov)
        return p_in if self.inside else 1.0 - p_in

    def p_inside(self, world_p: np.ndarray, cov: np.ndarray) -> float:
        """Probability that N(world_p, cov) lies inside the prism (along the nearest walls)."""
        d_m, normal = signed_distance(self.world_xy, world_p[:2])
        sigma_n = _sigma_along(cov[:2, :2], normal)
        p = float(norm.cdf(d_m / sigma_n))
        sigma_z = max(float(np.sqrt(max(cov[2, 2], 0.0))), MIN_SIGMA_M)
        if self.z_min is not None:
            p *= float(norm.cdf((world_p[2] - self.z_min) / sigma_z))
        if self.z_max is not None:
            p *= float(norm.cdf((self.z_max - world_p[2]) / sigma_z))
        return p

    def contains(self, world_p: np.ndarray) -> bool:
        """Whether the point itself is inside the prism."""
        z_ok = (self.z_min is None or world_p[2] >= self.z_min) and (
            self.z_max is None or world_p[2] <= self.z_max
        )
        return z_ok and signed_distance(self.world_xy, world_p[:2])[0] > 0.0


def p_allowed(
    regions: Iterable[RegionPrism], node_id: str, world_p: np.ndarray, cov: np.ndarray
) -> float:
    """Probability that the node is where every region applying to it allows (1.0 where
    none applies); regions are taken as independent constraints."""
    p = 1.0
    for region in regions:
        if region.applies(node_id):
            p *= region.p_allowed(world_p, cov)
    return p


def signed_distance(world_xy: np.ndarray, xy: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance of `xy` to the polygon's boundary, positive inside, and the unit normal of the
    nearest edge pointing inwards (n x 2 vertices, counter-clockwise)."""
    a = world_xy
    b = np.roll(world_xy, -1, axis=0)
    edge = b - a
    length2 = np.maximum((edge**2).sum(axis=1), 1e-18)
    s = np.clip(((xy - a) * edge).sum(axis=1) / length2, 0.0, 1.0)
    nearest = a + s[:, None] * edge
    dist = np.linalg.norm(xy - nearest, axis=1)
    k = int(np.argmin(dist))
    inward = np.array([-edge[k, 1], edge[k, 0]]) / np.sqrt(length2[k])
    sign = 1.0 if _inside(world_xy, xy) else -1.0
    return sign * float(dist[k]), inward


def _inside(world_xy: np.ndarray, xy: np.ndarray) -> bool:
    """Even-odd ray casting."""
    x, y = float(xy[0]), float(xy[1])
    a, b = world_xy, np.roll(world_xy, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.sum(crosses & (x < x_at)) % 2 == 1)


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _sigma_along(cov_xy: np.ndarray, normal: np.ndarray) -> float:
    return max(float(np.sqrt(max(float(normal @ cov_xy @ normal), 0.0))), MIN_SIGMA_M)
