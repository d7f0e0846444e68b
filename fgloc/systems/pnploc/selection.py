"""Anchor selection for a tracked tag (PnPLoc §II-E): drop what was heard too weakly, then keep
the TDoAs among the subset of anchors with the best GDOP at the tag's predicted position.

The subset is chosen from the pairs the tag heard in its last `window_s`, and chosen again
every half window or as soon as an anchor it had not heard is heard, so a walking tag moves
on to the anchors of the region it enters.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from fgloc.systems.pnploc.gdop import best_anchor_subset


@dataclass
class _TagChoice:
    heard: deque[tuple[float, str, str]] = field(default_factory=deque)
    anchors: frozenset[str] = frozenset()
    considered: frozenset[str] = frozenset()  # the anchors heard when it was chosen
    next_choice_s: float = -np.inf


class AnchorSelection:
    def __init__(self, max_anchors: int, window_s: float) -> None:
        self.max_anchors, self.window_s = max_anchors, window_s
        self._tags: dict[str, _TagChoice] = {}

    def admits(
        self,
        tag: str,
        a: str,
        b: str,
        t: float,
        world_p_tag: np.ndarray,
        anchor_xyz: Mapping[str, np.ndarray],
        height_known: bool,
    ) -> bool:
        """Whether the TDoA of `tag` between anchors `a` and `b` at `t` is among the chosen
        anchors' (choosing again when due, at `world_p_tag`)."""
        st = self._tags.setdefault(tag, _TagChoice())
        st.heard.append((t, a, b))
        while st.heard and st.heard[0][0] < t - self.window_s:
            st.heard.popleft()
        if t >= st.next_choice_s or not {a, b} <= st.considered:
            pairs = sorted({(x, y) for _, x, y in st.heard})
            st.considered = frozenset(n for pair in pairs for n in pair)
            choice = best_anchor_subset(
                world_p_tag, dict(anchor_xyz), pairs, self.max_anchors, height_known
            )
            st.anchors = frozenset(choice.anchors)
            st.next_choice_s = t + 0.5 * self.window_s
        return a in st.anchors and b in st.anchors

    def chosen(self, tag: str) -> frozenset[str]:
        st = self._tags.get(tag)
        return st.anchors if st is not None else frozenset()
