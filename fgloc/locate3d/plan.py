"""Which links to measure (Locate3D §2.2.1, Algorithm 1): a minimum spanning tree (Kruskal,
`scipy.sparse.csgraph`) over the feasible links, each weighted by its circle of uncertainty

    w = π r² f_θ σ_los

r the link's range (its `range_est`, else the distance between the ends' current
estimates), f_θ 1 for a range-only link and `ANGLE_FACTOR` where both ends see each other
inside their antennas' fields of view (`angle_ok`: the uncertainty is then a sector of the
circle, about 2σ_angle wide, not the whole circle), σ_los the range noise of a line-of-sight
link or, `NLOS_FACTOR` times larger, of one that is not.

Anchors are known together, so they are one vertex of the tree: a link to any anchor ties a
node to the world frame, which is how anchors' links are favoured. A network the feasible
links do not connect gives a tree per component, and the plan says how many.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from fgloc.measurements import Candidate, Measure

SIGMA_LOS_M = 0.1
NLOS_FACTOR = 3.0
ANGLE_FACTOR = 2.0 * np.deg2rad(4.0) / (2.0 * np.pi)  # a ±σ sector of the circle
ANCHORS_VERTEX = "__anchors__"


@dataclass(frozen=True)
class EdgePlan:
    measures: list[Measure]
    components: int  # trees in the plan (1: the feasible links connect every node)
    weight: float


def link_weight(range_m: float, angle_ok: bool | None, los: bool | None) -> float:
    f_theta = ANGLE_FACTOR if angle_ok else 1.0
    sigma = SIGMA_LOS_M * (NLOS_FACTOR if los is False else 1.0)
    return float(np.pi * range_m**2 * f_theta * sigma)


def plan_edges(
    candidates: Iterable[Candidate],
    anchors: Iterable[str] = (),
    world_p: Mapping[str, np.ndarray] | None = None,
) -> EdgePlan:
    """The spanning tree of the candidates by `link_weight`. A candidate without a range
    estimate takes the distance between `world_p` of its ends, and is skipped when neither
    is known; links between two anchors are not needed."""
    anchor_set = set(anchors)
    vertex = lambda n: ANCHORS_VERTEX if n in anchor_set else n  # noqa: E731
    best: dict[tuple[str, str], tuple[float, Candidate]] = {}
    for c in candidates:
        u, v = sorted((vertex(c.a), vertex(c.b)))
        if u == v:
            continue
        r = c.range_est
        if r is None and world_p is not None and c.a in world_p and c.b in world_p:
            r = float(np.linalg.norm(np.subtract(world_p[c.a], world_p[c.b])))
        if r is None:
            continue
        w = link_weight(r, c.angle_ok, c.los)
        if (u, v) not in best or w < best[(u, v)][0]:
            best[(u, v)] = (w, c)
    names = sorted({n for pair in best for n in pair})
    index = {n: i for i, n in enumerate(names)}
    if not best:
        return EdgePlan([], len(names), 0.0)
    rows = [index[u] for u, _ in best]
    cols = [index[v] for _, v in best]
    weights = [max(w, 1e-12) for w, _ in best.values()]  # csgraph takes 0 as no edge
    graph = coo_matrix((weights, (rows, cols)), shape=(len(names), len(names))).tocsr()
    tree = minimum_spanning_tree(graph).tocoo()
    chosen = {tuple(sorted((names[i], names[j]))) for i, j in zip(tree.row, tree.col, strict=True)}
    measures = [
        Measure(c.a, c.b, {"weight": round(w, 6)})
        for (u, v), (w, c) in best.items()
        if (u, v) in chosen
    ]
    components, _ = connected_components(graph, directed=False)
    return EdgePlan(measures, int(components), float(tree.sum()))
