"""How many independent errors a tag's recent TDoAs carry (see `TdoaConfig`).

A TDoA between anchors a and b is the difference of the tag's arrivals from b and from a.
What is wrong with an arrival, an NLOS excess or a late first path, stays wrong for a while,
and every TDoA with that anchor carries it: the ~100 TDoAs a tag hears from 16 anchors in a
round are not 100 independent measurements but about 15. The graph takes each TDoA as
independent, so each one's variance is scaled by n / (m - 1), n TDoAs among m anchors in the
tag's last `coherence_s`. The estimate hardly moves (every TDoA is scaled alike); what it
claims does.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Hashable, Sequence

Pair = tuple[Hashable, Hashable]


class ArrivalSharing:
    """Per tag, the TDoAs of its last `coherence_s` (one at a time, or an update's batch)
    and the anchors they name."""

    def __init__(self, coherence_s: float) -> None:
        self.coherence_s = coherence_s
        self._recent: dict[str, deque[tuple[float, Sequence[Pair]]]] = {}
        self._anchors: dict[str, Counter[Hashable]] = {}
        self._count: dict[str, int] = {}

    def variance_factor(self, tag: str, a: str, b: str, t: float) -> float:
        """Count this TDoA into the tag's window ending at `t`; the factor for it (>= 1)."""
        return self.add(tag, t, ((a, b),))

    def add(self, tag: str, t: float, pairs: Sequence[Pair]) -> float:
        """Count TDoAs of these anchor pairs, heard by `t`, into the tag's window; the
        factor n / (m - 1) for them (>= 1)."""
        recent = self._recent.setdefault(tag, deque())
        anchors = self._anchors.setdefault(tag, Counter())
        recent.append((t, pairs))
        anchors.update(end for pair in pairs for end in pair)
        n = self._count.get(tag, 0) + len(pairs)
        while recent and recent[0][0] < t - self.coherence_s:
            _, old = recent.popleft()
            n -= len(old)
            anchors.subtract(end for pair in old for end in pair)
            for name in {end for pair in old for end in pair}:
                if anchors[name] <= 0:
                    del anchors[name]
        self._count[tag] = n
        return max(1.0, n / max(len(anchors) - 1, 1))

    def pairs(self, tag: str) -> list[Pair]:
        """The distinct anchor pairs of the tag's TDoAs in its window, in first-heard order."""
        return list(dict.fromkeys(p for _, pairs in self._recent.get(tag, ()) for p in pairs))
