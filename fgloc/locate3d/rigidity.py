"""Which nodes a set of links determines (Locate3D §2.2.3), constructively: nodes whose tilt
is known (an IMU) have four unknowns each, position and yaw, and a link fixes them by rules
that each add a generically unique solution, so what they reach is uniquely determined:

- a placed node with a bearing to another placed node is oriented (its yaw, eq. 8);
- a placed, oriented node's bearing and range to another node places it;
- a node's own bearings and ranges to two placed nodes place and orient it (resection: the
  angle between its two bearings, yaw-free, and the two ranges);
- four ranges to placed nodes place a node (trilateration in 3-D);
- anchors are placed; with no anchor, the first node of a group is its frame's origin.

What no rule reaches is not uniquely determined by these links (this is a sufficient test:
a node it leaves open may still be fixed by a combination the rules do not try). The groups
of such nodes, connected among themselves, are the parts a plan must tie in: a critical
link joins a group to what is determined.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

TRILATERATION_RANGES = 4
RESECTION_BEARINGS = 2


@dataclass(frozen=True)
class Link:
    """A measured link: a and b ranged each other; `a_sees_b`: a measured b's angles."""

    a: str
    b: str
    a_sees_b: bool = False
    b_sees_a: bool = False


@dataclass
class Determinacy:
    placed: set[str] = field(default_factory=set)
    oriented: set[str] = field(default_factory=set)
    open_groups: list[set[str]] = field(default_factory=list)  # not placed, connected

    def determined(self, node: str) -> bool:
        return node in self.placed


def determinacy(nodes: Iterable[str], links: Sequence[Link], anchors: Iterable[str]) -> Determinacy:
    nodes = set(nodes)
    sees: dict[str, set[str]] = defaultdict(set)
    ranged: dict[str, set[str]] = defaultdict(set)
    for link in links:
        ranged[link.a].add(link.b)
        ranged[link.b].add(link.a)
        if link.a_sees_b:
            sees[link.a].add(link.b)
        if link.b_sees_a:
            sees[link.b].add(link.a)
    out = Determinacy(placed={a for a in anchors if a in nodes})
    if not out.placed and nodes:  # a local frame: the best-connected node at its origin
        root = max(sorted(nodes), key=lambda n: len(ranged[n]))
        out.placed.add(root)
        out.oriented.add(root)
    _propagate(out, nodes, sees, ranged)
    out.open_groups = _groups(nodes - out.placed, ranged)
    return out


def _propagate(
    out: Determinacy, nodes: set[str], sees: dict[str, set[str]], ranged: dict[str, set[str]]
) -> None:
    """Apply the rules until none adds anything, visiting a node again only when one of its
    neighbours changed (linear in the links)."""
    queue = deque(sorted(nodes))
    queued = set(queue)
    while queue:
        n = queue.popleft()
        queued.discard(n)
        changed = False
        if n in out.placed and n not in out.oriented and sees[n] & out.placed:
            out.oriented.add(n)
            changed = True
        if n not in out.placed:
            seen = any(n in sees[m] for m in ranged[n] & out.oriented)
            resected = len(sees[n] & out.placed) >= RESECTION_BEARINGS
            if seen or resected or len(ranged[n] & out.placed) >= TRILATERATION_RANGES:
                out.placed.add(n)
                changed = True
                if sees[n] & out.placed:
                    out.oriented.add(n)
        if changed:
            for m in (n, *sorted(ranged[n])):
                if m not in queued:
                    queue.append(m)
                    queued.add(m)


def _groups(open_nodes: set[str], ranged: dict[str, set[str]]) -> list[set[str]]:
    groups, left = [], set(open_nodes)
    while left:
        seed = left.pop()
        group, stack = {seed}, [seed]
        while stack:
            for m in ranged[stack.pop()] & left:
                left.discard(m)
                group.add(m)
                stack.append(m)
        groups.append(group)
    return sorted(groups, key=lambda g: (-len(g), sorted(g)[0]))
