"""What a set of anchors can and cannot determine, from their shape alone.

The anchors' positions, centred, have principal extents (RMS spread along each principal
axis). An extent no larger than the ranging resolution (the range sigma) carries no
information in that axis, so the set is, by its number of resolvable axes:

- 0: coincident — every range to them gives only the distance from one point;
- 1: colinear — the rotation of a node about the line is undetermined;
- 2: coplanar — a node has a mirror solution across the plane (a height ambiguity, unless a
  height or a moving anchor resolves it);
- 3: full 3-D geometry.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AnchorGeometry:
    """The resolvable axes of an anchor set and the directions it leaves undetermined."""

    n_anchors: int
    rank: int
    extents_m: tuple[float, ...]
    world_axes: np.ndarray  # rows: principal axes, largest extent first

    @property
    def kind(self) -> str:
        return ("coincident", "colinear", "coplanar", "3-D")[self.rank]

    def warning(self) -> str | None:
        """One sentence for a person, or None when the anchors span 3-D."""
        if self.n_anchors == 0 or self.rank == 3:
            return None
        if self.rank == 0:
            return (
                f"the {self.n_anchors} anchors are at one point (spread "
                f"{self.extents_m[0]:.3f} m): ranges to them give only a distance, a node's "
                "direction from them is undetermined"
            )
        axis = fmt_vec(canonical(self.world_axes[0]))
        if self.rank == 1:
            return (
                f"the {self.n_anchors} anchors lie on one line (direction {axis}): a node's "
                "rotation about that line is undetermined by them"
            )
        normal = fmt_vec(canonical(self.world_axes[2]))
        return (
            f"the {self.n_anchors} anchors lie in one plane (normal {normal}): a node ranging "
            "only them has a mirror solution across it (height ambiguity)"
        )


def anchor_geometry(world_p: Mapping[str, np.ndarray], resolution_m: float) -> AnchorGeometry:
    """Principal extents of the anchors; an axis counts when its extent exceeds
    `resolution_m` (the ranging sigma: a smaller spread is below what ranges resolve)."""
    points = np.array([np.asarray(p, float) for p in world_p.values()]).reshape(-1, 3)
    if len(points) == 0:
        return AnchorGeometry(0, 0, (), np.eye(3))
    centred = points - points.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=True)
    extents = np.zeros(3)
    extents[: len(s)] = s / np.sqrt(len(points))
    rank = int(np.sum(extents > resolution_m))
    return AnchorGeometry(len(points), rank, tuple(float(e) for e in extents), vt)


def canonical(v: np.ndarray) -> np.ndarray:
    """A direction's sign fixed: its largest component positive."""
    return v if v[np.argmax(np.abs(v))] >= 0 else -v


def fmt_vec(v: np.ndarray, digits: int = 2) -> str:
    return "(" + ", ".join(f"{c:.{digits}f}" for c in v) + ")"
