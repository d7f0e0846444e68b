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


class ArrivalSharing:
    def __init__(self, coherence_s: float) -> None:
        self.coherence_s = coherence_s
        self._recent: dict[str, deque[tuple[float, str, str]]] = {}
        self._anchors: dict[str, Counter[str]] = {}

    def variance_factor(self, tag: str, a: str, b: str, t: float) -> float:
        """Count this TDoA into the tag's window ending at `t`; the factor for it (>= 1)."""
        recent = self._recent.setdefault(tag, deque())
        anchors = self._anchors.setdefault(tag, Counter())
        recent.append((t, a, b))
        anchors.update((a, b))
        while recent and recent[0][0] < t - self.coherence_s:
            _, old_a, old_b = recent.popleft()
            anchors.subtract((old_a, old_b))
            for name in (old_a, old_b):
                if anchors[name] <= 0:
                    del anchors[name]
        return max(1.0, len(recent) / max(len(anchors) - 1, 1))

    def pairs(self, tag: str) -> list[tuple[str, str]]:
        """The distinct anchor pairs of the tag's TDoAs in its window, in first-heard order."""
        return list(dict.fromkeys((a, b) for _, a, b in self._recent.get(tag, ())))
