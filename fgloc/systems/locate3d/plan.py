"""Which links to measure (Locate3D §2.2.1, Algorithm 1): a minimum spanning tree (Kruskal,
`scipy.sparse.csgraph`) over the feasible links, each weighted by its circle of uncertainty

    w = π r² f_θ σ_los

r the link's range (its `range_est`, else the distance between the ends' current
estimates), f_θ 1 for a range-only link and `ANGLE_FACTOR` where both ends see each other
inside their antennas' fields of view (`angle_ok`: the uncertainty is then a sector of the
circle, about 2σ_angle wide, not the whole circle; `ONE_WAY_FACTOR` times that where only
one end will see the other, as `rounds.py` predicts), σ_los the range noise of a line-of-sight
link or, `NLOS_FACTOR` times larger, of one that is not.

Anchors are known together, so they are one vertex of the tree: a link to any anchor ties a
node to the world frame, which is how anchors' links are favoured. A network the feasible
links do not connect gives a tree per component, and the plan says how many. With `rigid`
(the default) the tree gets the critical links that tie in the parts it leaves free to move
(`rigidity.py`), marked `"critical": true`.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from fgloc.core.records import Candidate, Measure
from fgloc.systems.locate3d.rigidity import TRILATERATION_RANGES, Determinacy, Link, determinacy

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
    loops: int = 0  # links added beyond those to close the tree's longest loops


ONE_WAY_FACTOR = 2.0  # a bearing one way only: a sector too, but no heading for the seer


def link_weight(
    range_m: float, angle_ok: bool | None, los: bool | None, one_way: bool = False
) -> float:
    f_theta = ANGLE_FACTOR if angle_ok else ONE_WAY_FACTOR * ANGLE_FACTOR if one_way else 1.0
    sigma = SIGMA_LOS_M * (NLOS_FACTOR if los is False else 1.0)
    return float(np.pi * range_m**2 * f_theta * sigma)


def plan_edges(
    candidates: Iterable[Candidate],
    anchors: Iterable[str] = (),
    world_p: Mapping[str, np.ndarray] | None = None,
    rigid: bool = True,
    links_per_node: float | None = LINKS_PER_NODE,
    tree_rng: np.random.Generator | None = None,
    views: Mapping[tuple[str, str], bool] | None = None,
    measured: Collection[tuple[str, str]] = (),
) -> EdgePlan:
    """The spanning tree of the candidates by `link_weight`. A candidate without a range
    estimate takes the distance between `world_p` of its ends, and is skipped when neither
    is known; links between two anchors are not needed. With `tree_rng` the tree is a
    random spanning tree instead (a baseline), completed the same way.

    `views` says, per direction (a, b), whether a will see b (`rounds.py` predicts it where
    `angle_ok` is absent); without, a candidate's `angle_ok` says it both ways. `measured`
    links (sorted pairs) are in hand: they count towards the budget and the rigidity, and
    are not planned again."""
    candidates = list(candidates)  # read twice: the tree, then the measured links
    sees = _sees_of(views)
    anchor_set = set(anchors)
    vertex = lambda n: ANCHORS_VERTEX if n in anchor_set else n  # noqa: E731
    best: dict[tuple[str, str], tuple[float, Candidate]] = {}
    between_anchors: list[Candidate] = []
    for c in candidates:
        u, v = sorted((vertex(c.a), vertex(c.b)))
        if u == v:
            if c.a != c.b and sees(c, c.a, c.b) and sees(c, c.b, c.a):
                between_anchors.append(c)  # they orient the anchors (rigidity)
            continue
        r = c.range_est
        if r is None and world_p is not None and c.a in world_p and c.b in world_p:
            r = float(np.linalg.norm(np.subtract(world_p[c.a], world_p[c.b])))
        if r is None:
            continue
        ab, ba = sees(c, c.a, c.b), sees(c, c.b, c.a)
        w = link_weight(r, ab and ba, c.los, ab or ba)
        if (u, v) not in best or w < best[(u, v)][0]:
            best[(u, v)] = (w, c)
    if not best:
        return EdgePlan([], 0, 0.0)
    weights = [max(w, 1e-12) for w, _ in best.values()]  # csgraph takes 0 as no edge
    if tree_rng is not None:
        weights = list(tree_rng.uniform(1.0, 2.0, len(weights)))
    names, graph, tree = spanning_tree(list(best), weights)
    chosen = tree_pairs(names, tree)
    known = {n for c in candidates for n in (c.a, c.b)}
    done = {_pair(Candidate(a, b)) for a, b in measured if a != b and a in known and b in known}
    in_hand = _in_hand(candidates, done)
    measures = [
        Measure(c.a, c.b, {"weight": round(w, 6)})
        for (u, v), (w, c) in best.items()
        if (u, v) in chosen and _pair(c) not in done
    ]
    components, _ = connected_components(graph, directed=False)
    n_nodes = len({n for _, c in best.values() for n in (c.a, c.b)})
    budget = None if links_per_node is None else int(links_per_node * n_nodes)
    tree_links = [best[pair][1] for pair in chosen if _pair(best[pair][1]) not in done]
    between_anchors = [c for c in between_anchors if _pair(c) not in done]
    planned_links = tree_links + in_hand
    critical = (
        _critical_links(best, planned_links, anchor_set, between_anchors, budget, sees)
        if rigid
        else []
    )
    planned = chosen | {_pair(Candidate(vertex(m.a), vertex(m.b))) for m in critical}
    planned |= {_pair(Candidate(vertex(c.a), vertex(c.b))) for c in in_hand}
    left = 0 if budget is None else budget - len(measures) - len(in_hand) - len(critical)
    loops = _loop_links(best, planned, tree, names, left) if rigid and left > 0 else []
    weight = float(sum(best[pair][0] for pair in sorted(chosen)))
    return EdgePlan(measures + critical + loops, int(components), weight, len(critical), len(loops))


def _in_hand(candidates: Iterable[Candidate], done: set[tuple[str, str]]) -> list[Candidate]:
    """The measured links, once each, as candidates (a measured link that is none of the
    candidates stands in with no range estimate)."""
    found: dict[tuple[str, str], Candidate] = {}
    for c in candidates:
        if _pair(c) in done:
            found.setdefault(_pair(c), c)
    return [found.get(pair, Candidate(*pair)) for pair in sorted(done)]


def spanning_tree(
    pairs: Sequence[tuple[str, str]], weights: Sequence[float]
) -> tuple[list[str], csr_matrix, coo_matrix]:
    """Kruskal's minimum spanning tree (`scipy.sparse.csgraph`) of the weighted vertex
    pairs (each once, weights above 0): the vertices sorted, the graph, the tree (a forest
    where the pairs do not connect every vertex)."""
    names = sorted({n for pair in pairs for n in pair})
    index = {n: i for i, n in enumerate(names)}
    rows = [index[u] for u, _ in pairs]
    cols = [index[v] for _, v in pairs]
    graph = coo_matrix((list(weights), (rows, cols)), shape=(len(names), len(names))).tocsr()
    return names, graph, minimum_spanning_tree(graph).tocoo()


def tree_pairs(names: list[str], tree: coo_matrix) -> set[tuple[str, str]]:
    """The tree's edges as sorted vertex pairs."""
    return {
        (u, v) if u <= v else (v, u)
        for u, v in ((names[i], names[j]) for i, j in zip(tree.row, tree.col, strict=True))
    }


def _critical_links(
    best: dict[tuple[str, str], tuple[float, Candidate]],
    planned_links: list[Candidate],
    anchors: set[str],
    between_anchors: list[Candidate],
    budget: int | None,
    sees: Sees,
) -> list[Measure]:
    """Links beyond the tree that tie in the rigid groups it leaves floating (`rigidity.py`):
    in rounds, each floating group takes the lightest link with angles both ways to a node
    the reference holds (one such link fixes the whole group: the far end is placed by
    the near end's bearing and oriented by its own), or, where it has none, to another
    group, so that a later round can tie the two in together; until a round adds none or
    the budget of links is spent. Links between anchors with angles both ways come first:
    they orient the anchors, whose positions alone do not fix their bearings."""
    planned = planned_links + between_anchors
    nodes = {n for c in [*(c for _, c in best.values()), *between_anchors] for n in (c.a, c.b)}
    added = [Measure(c.a, c.b, {"critical": True}) for c in between_anchors]
    by_weight = sorted(best.values(), key=lambda wc: wc[0])
    have = {_pair(c) for c in planned}
    while budget is None or len(planned) < budget:
        state = determinacy(nodes, [_link(c, sees) for c in planned], anchors)
        round_links = _round(state, by_weight, have, sees)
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
    sees: Sees,
) -> list[tuple[float, Candidate]]:
    """Links for each floating group: one with angles to the reference if it can, else one
    with angles to another group (the lightest of each kind); a group with no angles to
    use gets ranges instead, enough to trilaterate one of its nodes. A group of one node
    is also tied in by a placed, oriented node that sees it (a bearing one way)."""
    floating = {g.id for g in state.groups if not g.reference}
    size = {g.id: len(g.members) for g in state.groups if not g.reference}
    to_reference: dict[int, tuple[float, Candidate]] = {}
    to_other: dict[int, tuple[float, Candidate]] = {}
    ranges: dict[str, list[tuple[float, Candidate]]] = {}
    for w, c in by_weight:
        if _pair(c) in have:
            continue
        if not (sees(c, c.a, c.b) and sees(c, c.b, c.a)):
            for near, far in ((c.a, c.b), (c.b, c.a)):
                if near not in state.placed and far in state.placed:
                    ranges.setdefault(near, []).append((w, c))
                    g = state.group_of.get(near)
                    alone = g in size and size[g] == 1
                    if alone and far in state.oriented and sees(c, far, near):
                        to_reference.setdefault(g, (w, c))  # type: ignore[arg-type]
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
    placed_ranges: dict[str, int] = {}
    for u, v in have:
        for near, far in ((u, v), (v, u)):
            if near not in state.placed and far in state.placed:
                placed_ranges[near] = placed_ranges.get(near, 0) + 1
    for group in state.groups:
        if group.id in floating and group.id not in tied:
            links = _trilateration_links(group.members - state.placed, ranges, placed_ranges)
            unique.update(dict.fromkeys(links))
    return sorted(unique, key=lambda wc: wc[0])


def _trilateration_links(
    members: set[str],
    ranges: dict[str, list[tuple[float, Candidate]]],
    placed_ranges: dict[str, int],
) -> list[tuple[float, Candidate]]:
    """The lightest ranges that give one of the group's nodes four to placed nodes (the
    node needing the least weight), or none where no node can get there."""
    options = []
    for n in sorted(members):
        need = TRILATERATION_RANGES - placed_ranges.get(n, 0)
        extra = ranges.get(n, [])[: max(need, 0)]
        if need > 0 and len(extra) == need:
            options.append((sum(w for w, _ in extra), n, extra))
    return min(options, key=lambda o: (o[0], o[1]))[2] if options else []


def _loop_links(
    best: dict[tuple[str, str], tuple[float, Candidate]],
    planned: set[tuple[str, str]],
    tree: coo_matrix,
    names: list[str],
    budget: int,
) -> list[Measure]:
    """What budget the tree and the critical links leave goes to loops. Along the tree, the
    uncertainty of where one end is seen from the other adds up link by link (the sum of
    the weights on the tree path between them); a candidate link whose own weight is far
    below that sum closes a loop that pins the drift down. The candidates that save the
    most (path weight less own weight) are taken, each node in one loop at most, so that
    the loops spread over the network."""
    index = {n: i for i, n in enumerate(names)}
    pool = [(u, v, w, c) for (u, v), (w, c) in best.items() if (u, v) not in planned]
    if not pool:
        return []
    path = _tree_path_weights(
        tree,
        np.array([index[u] for u, _, _, _ in pool]),
        np.array([index[v] for _, v, _, _ in pool]),
    )
    saving = path - np.array([w for _, _, w, _ in pool])
    used: set[str] = set()
    out: list[Measure] = []
    for k in np.argsort(-saving):
        u, v, w, c = pool[int(k)]
        if saving[k] <= 0 or len(out) >= budget:
            break
        if u in used or v in used:
            continue
        used |= {u, v}
        out.append(Measure(c.a, c.b, {"weight": round(w, 6), "loop": True}))
    return out


def _tree_path_weights(tree: coo_matrix, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The summed weight of the tree path between a[k] and b[k], for all k at once: depth
    from a root by Dijkstra on the tree, the lowest common ancestor by binary lifting. A
    pair in different trees of a forest gets an infinite path."""
    n = tree.shape[0]
    sym = (tree + tree.T).tocsr()
    depth_w = np.full(n, np.inf)
    hops = np.zeros(n, dtype=int)
    parent = np.arange(n)
    for root in range(n):
        if np.isfinite(depth_w[root]):
            continue
        order, pred = breadth_first_order(sym, root, directed=False, return_predecessors=True)
        depth_w[root] = 0.0
        for v in order[1:]:
            p = pred[v]
            parent[v] = p
            hops[v] = hops[p] + 1
            depth_w[v] = depth_w[p] + sym[p, v]
    levels = max(1, int(np.ceil(np.log2(max(hops.max(), 1) + 1))))
    up = [parent]
    for _ in range(levels):
        up.append(up[-1][up[-1]])
    x, y = a.copy(), b.copy()
    swap = hops[x] < hops[y]
    x[swap], y[swap] = y[swap], x[swap]
    for k in range(levels, -1, -1):  # lift x to y's depth
        lift = hops[x] - (1 << k) >= hops[y]
        x[lift] = up[k][x[lift]]
    for k in range(levels, -1, -1):
        differ = up[k][x] != up[k][y]
        x[differ], y[differ] = up[k][x[differ]], up[k][y[differ]]
    lca = np.where(x == y, x, parent[x])
    same_tree = up[-1][a] == up[-1][b]
    return np.where(same_tree, depth_w[a] + depth_w[b] - 2.0 * depth_w[lca], np.inf)


def _pair(c: Candidate) -> tuple[str, str]:
    u, v = sorted((c.a, c.b))
    return u, v


Sees = Callable[[Candidate, str, str], bool]


def _sees_of(views: Mapping[tuple[str, str], bool] | None) -> Sees:
    """Whether a will see b on candidate c: `views` where it says, else `angle_ok`."""
    if views is None:
        return lambda c, a, b: bool(c.angle_ok)
    return lambda c, a, b: views.get((a, b), bool(c.angle_ok))


def _link(c: Candidate, sees: Sees) -> Link:
    return Link(c.a, c.b, sees(c, c.a, c.b), sees(c, c.b, c.a))
