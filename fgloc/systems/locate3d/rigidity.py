"""Which nodes a set of links determines, and the rigid subgraphs they fall into (Locate3D
§2.2.3), constructively. Nodes whose tilt is known (an IMU) have four unknowns each,
position and yaw, and a link fixes them by rules that each add a generically unique
solution:

- a placed node with a bearing to another placed node is oriented (its yaw, eq. 8);
- a placed, oriented node's bearing and range to another node places it ("seen");
- a node's own bearings and ranges to two placed nodes place and orient it ("resection":
  the angle between its two bearings, yaw-free, and the two ranges);
- four ranges to placed nodes place a node ("trilateration" in 3-D).

A rigid subgraph grows by these rules from a seed: the anchors (placed in the world frame,
not oriented: a position does not say which way a node faces) or, where the anchors do not
reach, any node left over, which is the origin of a local frame. Two subgraphs that share
two nodes, or one node oriented in both, are one rigid body and merge (the anchors' group
absorbs any that holds two anchors). What the anchors' group holds at the end is uniquely
determined in the world; without anchors in a connected component, its largest group is
the component's reference frame. Every other group is rigid in itself but free to move
against the reference: the critical links a plan adds are the ones that join them.

The test is sufficient, not necessary (a node the rules leave in a floating group may still
be fixed by a combination they do not try), linear in the links, and it runs on a city.
Every rule it applies is a `Step`; `initialize.py` replays them to compute a start.
`rigidity_matrix` and `degrees_of_freedom` give the linear-algebra view of the same
question (the null space of the constraints' Jacobian), for checking it.
"""

from __future__ import annotations

import heapq
from collections import defaultdict, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from scipy.sparse import csr_matrix

TRILATERATION_RANGES = 4
RESECTION_BEARINGS = 2
WORLD = 0  # the anchors' group
WEAK_RULES = ("resection", "trilateration")


@dataclass(frozen=True)
class Link:
    """A measured link: a and b ranged each other; `a_sees_b`: a measured b's angles."""

    a: str
    b: str
    a_sees_b: bool = False
    b_sees_a: bool = False


@dataclass(frozen=True)
class Step:
    """One rule applied, in order. kind: "anchor", "seed", "place" (rule "seen",
    "resection" or "trilateration", from `refs`), "orient" (from bearings to `refs`) or
    "merge" (group `absorbed` into `group`, through the shared nodes `refs`)."""

    kind: str
    group: int
    node: str = ""
    rule: str = ""
    refs: tuple[str, ...] = ()
    absorbed: int = -1


@dataclass
class RigidGroup:
    id: int
    members: set[str]
    oriented: set[str]
    reference: bool  # the world (anchors) or its component's local reference frame
    anchors: int = 0


@dataclass
class Determinacy:
    placed: set[str] = field(default_factory=set)  # in a reference group: uniquely determined
    oriented: set[str] = field(default_factory=set)
    groups: list[RigidGroup] = field(default_factory=list)  # reference groups first
    group_of: dict[str, int] = field(default_factory=dict)
    steps: list[Step] = field(default_factory=list)
    component_of: dict[str, int] = field(default_factory=dict)  # connected by any link
    anchored: set[int] = field(default_factory=set)  # components that hold an anchor

    def determined(self, node: str) -> bool:
        return node in self.placed

    def has_world(self, node: str) -> bool:
        """Whether the node's component holds an anchor (else it has a frame of its own)."""
        return self.component_of[node] in self.anchored

    @property
    def open_groups(self) -> list[set[str]]:
        """The nodes of each floating group (not tied to a reference)."""
        return [g.members for g in self.groups if not g.reference]


def determinacy(nodes: Iterable[str], links: Sequence[Link], anchors: Iterable[str]) -> Determinacy:
    nodes = set(nodes)
    return _Decomposition(nodes, links, [a for a in sorted(set(anchors)) if a in nodes]).run()


class _Decomposition:
    def __init__(self, nodes: set[str], links: Sequence[Link], anchors: list[str]) -> None:
        self.nodes = nodes
        self.anchors = anchors
        self.sees: dict[str, set[str]] = defaultdict(set)
        self.ranged: dict[str, set[str]] = defaultdict(set)
        for link in links:
            self.ranged[link.a].add(link.b)
            self.ranged[link.b].add(link.a)
            if link.a_sees_b:
                self.sees[link.a].add(link.b)
            if link.b_sees_a:
                self.sees[link.b].add(link.a)
        self.members: dict[int, set[str]] = {}
        self.oriented: dict[int, set[str]] = {}
        self.of: dict[str, set[int]] = defaultdict(set)
        self.merged_into: dict[int, int] = {}
        self.steps: list[Step] = []
        self.queue: deque[str] = deque()
        self.queued: set[str] = set()

    def run(self) -> Determinacy:
        self._new_group(WORLD)
        for a in self.anchors:
            self._place(WORLD, a, Step("anchor", WORLD, a))
        self._grow(WORLD, self.anchors)
        mutual = {n: sum(1 for m in self.sees[n] if n in self.sees[m]) for n in self.nodes}
        order = sorted(self.nodes, key=lambda n: (-mutual[n], -len(self.sees[n]), n))
        for seed in order:
            if not self.of[seed]:
                g = self._new_group(len(self.members) + len(self.merged_into))
                self._place(g, seed, Step("seed", g, seed))
                if self.sees[seed]:
                    self.oriented[g].add(seed)
                self._grow(g, [seed])
        return self._result()

    def _new_group(self, g: int) -> int:
        self.members[g], self.oriented[g] = set(), set()
        return g

    def _find(self, g: int) -> int:
        while g in self.merged_into:
            g = self.merged_into[g]
        return g

    def _push(self, nodes: Iterable[str]) -> None:
        for n in nodes:
            if n not in self.queued:
                self.queue.append(n)
                self.queued.add(n)

    def _grow(self, g: int, frontier: Iterable[str]) -> None:
        """Apply the rules to group g until none adds anything, visiting a node again only
        when a neighbour changed (linear in the links). Bearings seen from an oriented node
        go first; a resection or a trilateration waits until no such bearing is left, and
        then the best-supported one is taken: the sets come out the same in any order, but
        the start `initialize.py` replays from them is only as good as its weakest step."""
        for n in frontier:
            self._push([n, *sorted(self.ranged[n])])
        deferred: list[tuple[int, int, str]] = []  # a heap: resections first, then support
        while True:
            while self.queue:
                n = self.queue.popleft()
                self.queued.discard(n)
                g = self._find(g)
                step = self._rule(g, n)
                if step is not None and step.rule in WEAK_RULES:
                    rank = 0 if step.rule == "resection" else 1
                    heapq.heappush(deferred, (rank, -len(step.refs), n))
                elif step is not None:
                    self._take(g, n, step)
            g = self._find(g)
            while deferred:
                n = heapq.heappop(deferred)[2]
                step = self._rule(g, n)
                if step is not None:
                    self._take(g, n, step)
                    break
            else:
                return

    def _take(self, g: int, n: str, step: Step) -> None:
        if step.kind == "orient":
            self._orient(g, n, list(step.refs))
        else:
            self._place(g, n, step)
            g = self._find(g)
            if n in self.members[g] and n not in self.oriented[g]:
                seen = sorted(self.sees[n] & self.members[g])
                if seen:
                    self._orient(g, n, seen)
        self._push([n, *sorted(self.ranged[n])])

    def _rule(self, g: int, n: str) -> Step | None:
        """The rule that now applies to n in group g, if any."""
        members, oriented = self.members[g], self.oriented[g]
        if n in members:
            seen = sorted(self.sees[n] & members)
            return Step("orient", g, n, refs=tuple(seen)) if seen and n not in oriented else None
        by = sorted(m for m in self.ranged[n] & oriented if n in self.sees[m])
        if by:
            return Step("place", g, n, "seen", (by[0],))
        own = sorted(self.sees[n] & members)
        if len(own) >= RESECTION_BEARINGS:
            return Step("place", g, n, "resection", tuple(own))
        near = sorted(self.ranged[n] & members)
        if len(near) >= TRILATERATION_RANGES:
            return Step("place", g, n, "trilateration", tuple(near))
        return None

    def _place(self, g: int, n: str, step: Step) -> None:
        self.members[g].add(n)
        self.of[n].add(g)
        self.steps.append(step)
        self._merge_through(g, n)

    def _orient(self, g: int, n: str, seen: list[str]) -> None:
        self.oriented[g].add(n)
        self.steps.append(Step("orient", g, n, refs=tuple(seen)))
        self._merge_through(g, n)

    def _merge_through(self, g: int, n: str) -> None:
        """Merge g with every other group n is in, where they now share two nodes or n is
        oriented in both; then the same for the nodes a merge brought in."""
        check = [n]
        while check:
            m = check.pop()
            for other in sorted(self.of[m]):
                g, other = self._find(g), self._find(other)
                if g == other:
                    continue
                small, large = sorted((self.members[g], self.members[other]), key=len)
                shared = sorted(x for x in small if x in large)
                both = m in self.oriented[g] and m in self.oriented[other]
                if len(shared) >= 2 or both:
                    moved = self._merge(g, other, tuple([m] if both else shared[:2]))
                    check += [x for x in moved if len(self.of[x]) > 1]

    def _merge(self, g: int, other: int, shared: tuple[str, ...]) -> list[str]:
        keep, gone = sorted((g, other), key=lambda k: (k != WORLD, -len(self.members[k]), k))
        self.steps.append(Step("merge", keep, refs=shared, absorbed=gone))
        self.merged_into[gone] = keep
        moved = sorted(self.members.pop(gone))
        self.members[keep].update(moved)
        self.oriented[keep] |= self.oriented.pop(gone)
        for m in moved:
            self.of[m].discard(gone)
            self.of[m].add(keep)
        self._push(moved)
        return moved

    def _result(self) -> Determinacy:
        component_of = self._components()
        anchored = {component_of[a] for a in self.anchors}
        reference: dict[int, int] = {}  # component -> its reference group
        live = sorted(self.members, key=lambda g: (g != WORLD, -len(self.members[g]), g))
        for g in live:
            for c in {component_of[m] for m in self.members[g]}:
                if c not in reference and (g == WORLD or c not in anchored):
                    reference[c] = g
        anchors = set(self.anchors)
        ref_groups = set(reference.values())
        groups = [
            RigidGroup(g, set(self.members[g]), set(self.oriented[g]), g in ref_groups)
            for g in live
            if self.members[g]
        ]
        for grp in groups:
            grp.anchors = len(grp.members & anchors)
        groups.sort(key=lambda grp: (not grp.reference, grp.id != WORLD, -len(grp.members)))
        rank = {grp.id: k for k, grp in enumerate(groups)}
        group_of = {n: min(self.of[n], key=lambda g: rank[g]) for n in self.nodes}
        placed = {n for n in self.nodes if groups[rank[group_of[n]]].reference}
        oriented = {n for n in placed if n in self.oriented[group_of[n]]}
        return Determinacy(placed, oriented, groups, group_of, self.steps, component_of, anchored)

    def _components(self) -> dict[str, int]:
        component_of: dict[str, int] = {}
        count = 0
        for start in sorted(self.nodes):
            if start in component_of:
                continue
            k = component_of[start] = count
            count += 1
            stack = [start]
            while stack:
                for m in self.ranged[stack.pop()]:
                    if m not in component_of:
                        component_of[m] = k
                        stack.append(m)
        return component_of


def rigidity_matrix(
    links: Sequence[Link],
    where: dict[str, np.ndarray],
    yaw: dict[str, float],
    fixed: Iterable[str] = (),
) -> tuple[csr_matrix, list[str]]:
    """The rigidity matrix of the links at a layout: a row per constraint (a range; a
    bearing's two angles, seen by its measuring node), a column per unknown — x, y, z and
    yaw of every node, less the positions of those in `fixed` (anchors: their yaw stays an
    unknown). Each row is the constraint's gradient; motions in its null space move no
    measurement. Sparse: four nonzeros a node per row at most."""
    import numpy as np
    from scipy.sparse import coo_matrix

    fixed = set(fixed)
    nodes = sorted({n for link in links for n in (link.a, link.b)})
    col = {n: 4 * k for k, n in enumerate(nodes)}
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []

    def put(r: int, node: str, grad_p: np.ndarray, grad_yaw: float) -> None:
        c = col[node]
        for k in range(3):
            if node not in fixed and grad_p[k] != 0.0:
                rows.append(r)
                cols.append(c + k)
                vals.append(float(grad_p[k]))
        if grad_yaw != 0.0:
            rows.append(r)
            cols.append(c + 3)
            vals.append(float(grad_yaw))

    r = 0
    for link in links:
        d = where[link.b] - where[link.a]
        dist = float(np.linalg.norm(d))
        u = d / dist
        put(r, link.a, -u, 0.0)
        put(r, link.b, u, 0.0)
        r += 1
        for a, b, sees in ((link.a, link.b, link.a_sees_b), (link.b, link.a, link.b_sees_a)):
            if not sees:
                continue
            dab = where[b] - where[a]
            horiz = float(np.hypot(dab[0], dab[1]))
            # azimuth in a's levelled frame: atan2(dy, dx) - yaw_a
            g_az = np.array([-dab[1], dab[0], 0.0]) / max(horiz**2, 1e-12)
            put(r, b, g_az, 0.0)
            put(r, a, -g_az, -1.0)
            r += 1
            # elevation: atan2(dz, horizontal), yaw-free
            g_el = np.array([-dab[0] * dab[2], -dab[1] * dab[2], horiz**2]) / max(
                horiz * float(dab @ dab), 1e-12
            )
            put(r, b, g_el, 0.0)
            put(r, a, -g_el, 0.0)
            r += 1
    matrix = coo_matrix((vals, (rows, cols)), shape=(r, 4 * len(nodes))).tocsr()
    known = {col[n] + k for n in fixed if n in col for k in range(3)}
    keep = [c for c in range(4 * len(nodes)) if c not in known]
    return matrix[:, keep], nodes


def degrees_of_freedom(matrix: csr_matrix, tolerance: float = 1e-8, most: int = 24) -> int:
    """How many independent motions leave every constraint unchanged: the dimension of the
    rigidity matrix's null space, counted as the eigenvalues of RᵀR below `tolerance`
    (relative to the largest), found by sparse shift-invert Lanczos near zero (at most
    `most` of them: more means a network far from rigid). Columns no row touches (a
    node's yaw that it never measured with) are motions too."""
    import numpy as np
    from scipy.sparse.linalg import eigsh

    gram = (matrix.T @ matrix).tocsc()
    touched = np.asarray(abs(gram).sum(axis=0)).ravel() > 0
    free = int(np.count_nonzero(~touched))
    gram = gram[touched][:, touched]
    size = gram.shape[0]
    if size == 0:
        return free
    scale = float(abs(gram).max())
    k = min(most, size - 1)
    if k < 1 or size <= 64:
        values = np.linalg.eigvalsh(gram.toarray())
    else:
        shift = -1e-6 * scale  # just below zero: the factorization stays regular
        values = eigsh(gram, k=k, sigma=shift, which="LM")[0]
    return free + int(np.count_nonzero(values < tolerance * scale))
