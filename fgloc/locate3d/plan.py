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
links do not connect gives a tree per component, and the plan says how many. With `rigid`
(the default) the tree gets the critical links that tie in the parts it leaves free to move
(`rigidity.py`), marked `"critical": true`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from fgloc.locate3d.rigidity import Link, determinacy
from fgloc.measurements import Candidate, Measure

SIGMA_LOS_M = 0.1
NLOS_FACTOR = 3.0
ANGLE_FACTOR = 2.0 * np.deg2rad(4.0) / (2.0 * np.pi)  # a ±σ sector of the circle
ANCHORS_VERTEX = "__anchors__"


@dataclass(frozen=True)
class EdgePlan:
    measures: list[Measure]
    components: int  # trees in the plan (1: the feasible links connect every node)
    weight: float  # of the tree
    critical: int = 0  # links added beyond the tree for rigidity


def link_weight(range_m: float, angle_ok: bool | None, los: bool | None) -> float:
    f_theta = ANGLE_FACTOR if angle_ok else 1.0
    sigma = SIGMA_LOS_M * (NLOS_FACTOR if los is False else 1.0)
    return float(np.pi * range_m**2 * f_theta * sigma)


def plan_edges(
    candidates: Iterable[Candidate],
    anchors: Iterable[str] = (),
    world_p: Mapping[str, np.ndarray] | None = None,
    rigid: bool = True,
) -> EdgePlan:
    """The spanning tree of the candidates by `link_weight`. A candidate without a range
    estimate takes the distance between `world_p` of its ends, and is skipped when neither
    is known; links between two anchors are not needed."""
    anchor_set = set(anchors)
    vertex = lambda n: ANCHORS_VERTEX if n in anchor_set else n  # noqa: E731
    best: dict[tuple[str, str], tuple[float, Candidate]] = {}
    between_anchors: list[Candidate] = []
    for c in candidates:
        u, v = sorted((vertex(c.a), vertex(c.b)))
        if u == v:
            if c.a != c.b and c.angle_ok:
                between_anchors.append(c)  # they orient the anchors (rigidity)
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
    chosen: set[tuple[str, str]] = set()
    for i, j in zip(tree.row, tree.col, strict=True):
        u, v = sorted((names[i], names[j]))
        chosen.add((u, v))
    measures = [
        Measure(c.a, c.b, {"weight": round(w, 6)})
        for (u, v), (w, c) in best.items()
        if (u, v) in chosen
    ]
    components, _ = connected_components(graph, directed=False)
    critical = _critical_links(best, chosen, anchor_set, between_anchors) if rigid else []
    return EdgePlan(measures + critical, int(components), float(tree.sum()), len(critical))


def _critical_links(
    best: dict[tuple[str, str], tuple[float, Candidate]],
    chosen: set[tuple[str, str]],
    anchors: set[str],
    between_anchors: list[Candidate],
) -> list[Measure]:
    """Links beyond the tree that tie in what it leaves undetermined (`rigidity.py`): in
    rounds, each open node takes the lightest links the rules can use now — one with angles
    both ways to a node that is placed and oriented, or else two to placed nodes (a
    resection) — until a round adds none. Links between anchors with angles both ways come
    first: they orient the anchors, whose positions alone do not fix their bearings."""
    planned = [best[pair][1] for pair in chosen] + between_anchors
    nodes = {n for c in [*(c for _, c in best.values()), *between_anchors] for n in (c.a, c.b)}
    added = [Measure(c.a, c.b, {"critical": True}) for c in between_anchors]
    by_node: dict[str, list[tuple[float, Candidate]]] = {}
    for w, c in sorted(best.values(), key=lambda wc: wc[0]):
        if c.angle_ok:
            for n in (c.a, c.b):
                by_node.setdefault(n, []).append((w, c))
    while True:
        state = determinacy(nodes, [_link(c) for c in planned], anchors)
        have = {tuple(sorted((c.a, c.b))) for c in planned}
        round_links: list[tuple[float, Candidate]] = []
        for n in sorted(nodes - state.placed):
            usable = [
                (w, c)
                for w, c in by_node.get(n, [])
                if (c.b if c.a == n else c.a) in state.placed
                and tuple(sorted((c.a, c.b))) not in have
            ]
            to_oriented = [
                wc for wc in usable if (wc[1].b if wc[1].a == n else wc[1].a) in state.oriented
            ]
            round_links += to_oriented[:1] or (usable[:2] if len(usable) >= 2 else [])
        if not round_links:
            return added
        for w, c in dict.fromkeys(round_links):
            planned.append(c)
            added.append(Measure(c.a, c.b, {"weight": round(w, 6), "critical": True}))


def _link(c: Candidate) -> Link:
    return Link(c.a, c.b, bool(c.angle_ok), bool(c.angle_ok))
