"""A node heard but not in the graph yet: what it has buffered to enter from, and the prior
it enters with."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from fgloc.core.records import Range, Tdoa
from fgloc.estimator.initialize import LvSolution


@dataclass
class PendingNode:
    node_id: str
    first_t: float
    # (t, other node, other end position when heard, sigma for the aperture, the other
    # end's own position sigma, the record)
    ranges: deque[tuple[float, str, np.ndarray, float, float, Range]] = field(default_factory=deque)
    altitudes: deque[tuple[float, float, float | None]] = field(default_factory=deque)
    tdoas: deque[tuple[float, Tdoa]] = field(default_factory=deque)  # between anchors
    last_attempt_t: float = -np.inf
    solved: bool = False  # the last attempt ran the solver (it costs time)


def entry_priority(node: PendingNode) -> tuple[int, int, float, float]:
    """Best-determined first: the most ranges in its aperture (a real node soon has tens, an
    ID heard once a few), then the most distinct other ends, then the longest waiting."""
    ends = {other for _, other, *_ in node.ranges}
    return (-len(node.ranges), -len(ends), node.last_attempt_t, node.first_t)


def entry_prior(
    fit_cov: np.ndarray, inflation: float, floor_xy_m: float, floor_z_m: float
) -> np.ndarray:
    """Position prior of a node entering: the fit's own position covariance inflated, never
    tighter than `floor_xy_m` horizontally nor `floor_z_m` in height (the altitude it was
    fixed to)."""
    cov = inflation**2 * fit_cov[:3, :3]
    cov[0, 0] = max(cov[0, 0], floor_xy_m**2)
    cov[1, 1] = max(cov[1, 1], floor_xy_m**2)
    cov[2, 2] = max(cov[2, 2], floor_z_m**2)
    return cov


def with_inherited_error(sol: LvSolution, node: PendingNode) -> LvSolution:
    """The fit's covariance plus the error the node inherits from its other ends: an other
    end's own position error is common to all its ranges, so more ranges do not average it
    away (a UAV's GPS bias moves every node fitted from it). Independent other ends combine
    as information, each counted once."""
    sigma_by_end = {other: s for _, other, _, _, s, _ in node.ranges}
    if not sigma_by_end or min(sigma_by_end.values()) <= 0.0:
        return sol  # an exact end (an anchor) carries no common error
    inherited_var = 1.0 / sum(1.0 / s**2 for s in sigma_by_end.values())
    cov = sol.cov.copy()
    axes = 2 if sol.cov[2, 2] == 0.0 else 3  # a height fixed from altitude stays fixed
    cov[:axes, :axes] += inherited_var * np.eye(axes)
    return replace(sol, cov=cov)


def end_sigmas(node: PendingNode) -> np.ndarray:
    """Per buffered range (the aperture's rows): its other end's own position sigma (m)."""
    return np.array([s for _, _, _, _, s, _ in node.ranges], float)


def node_other_ends(node: PendingNode) -> np.ndarray:
    """Where the other ends of a pending node's ranges were when heard (n x 3)."""
    return np.array([c for _, _, c, *_ in node.ranges]).reshape(-1, 3)


def fixed_height(node: PendingNode) -> float | None:
    """The height an aperture's fit is held at: the median of the node's own altitudes."""
    return float(np.median([z for _, z, _ in node.altitudes])) if node.altitudes else None
