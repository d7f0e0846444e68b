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

from fgloc.locate3d.rigidity import TRILATERATION_RANGES, Determinacy, Link, determinacy
from fgloc.measurements import Candidate, Measure

SIGMA_LOS_M = 0.1
NLOS_FACTOR = 3.0
ANGLE_FACTOR = 2.0 * np.deg2rad(4.0) / (2.0 * np.pi)  # a ±σ sector of the circle
ANCHORS_VERTEX = "__anchors__"
LINKS_PER_NODE = 1.5  # the most a plan measures, tree and critical links together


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
    links_per_node: float | None = LINKS_PER_NODE,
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
    n_nodes = len({n for _, c in best.values() for n in (c.a, c.b)})
    budget = None if links_per_node is None else int(links_per_node * n_nodes)
    critical = _critical_links(best, chosen, anchor_set, between_anchors, budget) if rigid else []
    return EdgePlan(measures + critical, int(components), float(tree.sum()), len(critical))


def _critical_links(
    best: dict[tuple[str, str], tuple[float, Candidate]],
    chosen: set[tuple[str, str]],
    anchors: set[str],
    between_anchors: list[Candidate],
    budget: int | None,
) -> list[Measure]:
    """Links beyond the tree that tie in the rigid groups it leaves floating (`rigidity.py`):
    in rounds, each floating group takes the lightest link with angles both ways to a node
    the reference holds (one such link fixes the whole group: the far end is placed by
    the near end's bearing and oriented by its own), or, where it has none, to another
    group, so that a later round can tie the two in together; until a round adds none or
    the budget of links is spent. Links between anchors with angles both ways come first:
    they orient the anchors, whose positions alone do not fix their bearings."""
    planned = [best[pair][1] for pair in chosen] + between_anchors
    nodes = {n for c in [*(c for _, c in best.values()), *between_anchors] for n in (c.a, c.b)}
    added = [Measure(c.a, c.b, {"critical": True}) for c in between_anchors]
    by_weight = sorted(best.values(), key=lambda wc: wc[0])
    have = {_pair(c) for c in planned}
    while budget is None or len(planned) < budget:
        state = determinacy(nodes, [_link(c) for c in planned], anchors)
        round_links = _round(state, by_weight, have)
        if budget is not None:
            round_links = round_links[: budget - len(planned)]
        if not round_links:
            return added
        for w, c in round_links:
            planned.append(c)
            have.add(_pair(c))
            added.append(Measure(c.a, c.b, {"weight": round(w, 6), "critical": True}))
    return added


def _round(
    state: Determinacy,
    by_weight: list[tuple[float, Candidate]],
    have: set[tuple[str, str]],
) -> list[tuple[float, Candidate]]:
    """Links for each floating group: one with angles to the reference if it can, else one
    with angles to another group (the lightest of each kind); a group with no angles to
    use gets ranges instead, enough to trilaterate one of its nodes."""
    floating = {g.id for g in state.groups if not g.reference}
    to_reference: dict[int, tuple[float, Candidate]] = {}
    to_other: dict[int, tuple[float, Candidate]] = {}
    ranges: dict[str, list[tuple[float, Candidate]]] = {}
    for w, c in by_weight:
        if _pair(c) in have:
            continue
        if not c.angle_ok:
            for near, far in ((c.a, c.b), (c.b, c.a)):
                if near not in state.placed and far in state.placed:
                    ranges.setdefault(near, []).append((w, c))
            continue
        for near, far in ((c.a, c.b), (c.b, c.a)):
            g = state.group_of.get(near)
            if g not in floating or g is None:
                continue
            if far in state.placed:
                to_reference.setdefault(g, (w, c))
            elif state.group_of.get(far) != g:
                to_other.setdefault(g, (w, c))
    picks = [to_reference.get(g) or to_other.get(g) for g in sorted(floating)]
    unique = dict.fromkeys(wc for wc in picks if wc is not None)
    tied = set(to_reference) | set(to_other)
    for group in state.groups:
        if group.id in floating and group.id not in tied:
            unique.update(dict.fromkeys(_trilateration_links(group.members, ranges, state, have)))
    return sorted(unique, key=lambda wc: wc[0])


def _trilateration_links(
    members: set[str],
    ranges: dict[str, list[tuple[float, Candidate]]],
    state: Determinacy,
    have: set[tuple[str, str]],
) -> list[tuple[float, Candidate]]:
    """The lightest ranges that give one of the group's nodes four to placed nodes (the
    node needing the least weight), or none where no node can get there."""
    placed_ranges = {n: 0 for n in members}
    for u, v in have:
        for near, far in ((u, v), (v, u)):
            if near in placed_ranges and far in state.placed:
                placed_ranges[near] += 1
    options = []
    for n in sorted(members - state.placed):
        need = TRILATERATION_RANGES - placed_ranges[n]
        extra = ranges.get(n, [])[: max(need, 0)]
        if len(extra) == need:
            options.append((sum(w for w, _ in extra), n, extra))
    return min(options, key=lambda o: (o[0], o[1]))[2] if options else []


def _pair(c: Candidate) -> tuple[str, str]:
    u, v = sorted((c.a, c.b))
    return u, v


def _link(c: Candidate) -> Link:
    return Link(c.a, c.b, bool(c.angle_ok), bool(c.angle_ok))
