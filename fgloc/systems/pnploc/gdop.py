"""Geometric dilution of precision of TDoA pairs (PnPLoc §II-D, §II-E).

Each overheard exchange between anchors a and b gives one TDoA with its own noise (the
exchanges are separate measurements, not differences of common arrivals), so for a tag at
`world_p_tag` the rows of the design matrix are the TDoA's gradient

    h = (p_tag - p_b) / |p_tag - p_b| - (p_tag - p_a) / |p_tag - p_a|

weighted by 1/σ, and the position covariance is (HᵀH)⁻¹. GDOP is sqrt(trace) of it at unit σ:
how many metres of position error one metre of TDoA error becomes. With a known height
only x and y are estimated (the horizontal DOP).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

NORM_EPS_M = 1e-9
Pair = tuple[str, str]


def tdoa_gradients(
    world_p_tag: np.ndarray, world_p_a: np.ndarray, world_p_b: np.ndarray
) -> np.ndarray:
    """The TDoA's gradient w.r.t. the tag's position, one row per pair (n x 3)."""
    from_a = world_p_tag - np.atleast_2d(world_p_a)
    from_b = world_p_tag - np.atleast_2d(world_p_b)
    unit_a = from_a / (np.linalg.norm(from_a, axis=1, keepdims=True) + NORM_EPS_M)
    unit_b = from_b / (np.linalg.norm(from_b, axis=1, keepdims=True) + NORM_EPS_M)
    return np.asarray(unit_b - unit_a)


def position_cov(
    world_p_tag: np.ndarray,
    world_p_a: np.ndarray,
    world_p_b: np.ndarray,
    sigma_m: np.ndarray | float = 1.0,
    height_known: bool = False,
) -> np.ndarray | None:
    """The covariance (3x3, or 2x2 with a known height) of a tag's position from these
    pairs' TDoAs with standard deviations `sigma_m`; None where they do not determine it."""
    grad = tdoa_gradients(world_p_tag, world_p_a, world_p_b)
    if height_known:
        grad = grad[:, :2]
    weighted = grad / np.broadcast_to(np.asarray(sigma_m, dtype=float), (len(grad),))[:, None]
    info = weighted.T @ weighted
    eig = np.linalg.eigvalsh(info)
    if eig[0] <= 1e-9 * max(1.0, float(eig[-1])):
        return None
    return np.asarray(np.linalg.inv(info))


def gdop(
    world_p_tag: np.ndarray,
    world_p_a: np.ndarray,
    world_p_b: np.ndarray,
    height_known: bool = False,
) -> float:
    """sqrt(trace((HᵀH)⁻¹)) at unit σ; infinite where the pairs do not fix the tag."""
    return gdop_of_gradients(tdoa_gradients(world_p_tag, world_p_a, world_p_b), height_known)


def gdop_of_gradients(grad: np.ndarray, height_known: bool = False) -> float:
    """GDOP from the TDoA gradient rows themselves (one per pair): the square root of the
    sum of the inverse eigenvalues of HᵀH; infinite where it is singular (the test of
    `position_cov`)."""
    g = grad[:, :2] if height_known else grad
    eig = np.linalg.eigvalsh(g.T @ g)
    if eig[0] <= 1e-9 * max(1.0, float(eig[-1])):
        return float("inf")
    return float(np.sqrt(np.sum(1.0 / eig)))


@dataclass(frozen=True)
class AnchorChoice:
    """The anchors chosen, the pairs among them that were heard, and their GDOP."""

    anchors: tuple[str, ...]
    pairs: tuple[Pair, ...]
    gdop: float


MAX_SUBSETS = 500  # more subsets than this: drop anchors one at a time instead


def best_anchor_subset(
    world_p_tag: np.ndarray,
    anchor_xyz: dict[str, np.ndarray],
    pairs: Sequence[Pair],
    max_anchors: int,
    height_known: bool = False,
) -> AnchorChoice:
    """Among subsets of at most `max_anchors` of the anchors in `pairs`, the one whose heard
    pairs give the lowest GDOP at `world_p_tag` (PnPLoc §II-E). With equal σ a larger set
    never has a worse GDOP, so only sets of the largest size allowed compete: all of them
    when there are at most `MAX_SUBSETS`, else the set left by dropping, one at a time, the
    anchor whose loss raises the GDOP least. `gdop` is infinite when no subset fixes the tag."""
    names = sorted({n for pair in pairs for n in pair})
    size = min(max_anchors, len(names))
    if math.comb(len(names), size) <= MAX_SUBSETS:
        candidates = [
            _choice(world_p_tag, anchor_xyz, pairs, s, height_known)
            for s in itertools.combinations(names, size)
        ]
        return min(candidates, key=lambda c: c.gdop, default=AnchorChoice((), (), math.inf))
    kept = _choice(world_p_tag, anchor_xyz, pairs, tuple(names), height_known)
    while len(kept.anchors) > size:
        kept = min(
            (
                _choice(
                    world_p_tag,
                    anchor_xyz,
                    pairs,
                    tuple(n for n in kept.anchors if n != drop),
                    height_known,
                )
                for drop in kept.anchors
            ),
            key=lambda c: c.gdop,
        )
    return kept


def _choice(
    world_p_tag: np.ndarray,
    anchor_xyz: dict[str, np.ndarray],
    pairs: Sequence[Pair],
    subset: tuple[str, ...],
    height_known: bool,
) -> AnchorChoice:
    chosen = set(subset)
    used = tuple(p for p in pairs if p[0] in chosen and p[1] in chosen)
    if not used:
        return AnchorChoice(subset, used, math.inf)
    world_a = np.array([anchor_xyz[a] for a, _ in used])
    world_b = np.array([anchor_xyz[b] for _, b in used])
    return AnchorChoice(subset, used, gdop(world_p_tag, world_a, world_b, height_known))
