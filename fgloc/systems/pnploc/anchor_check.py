"""Is an anchor where it was surveyed? (fgloc issue 24: an anchor 3 m off its surveyed
position must be detected and reported, and the tags must still localise.)

An anchor off its survey makes every TDoA with it wrong, by an amount that changes with
where the tag is, while the other anchors' TDoAs are wrong only where they are paired with
it. So the TDoAs' innovations are taken back to the anchors (`arrivals.anchor_residuals`:
each anchor's pseudo-range residual after a robust fit of the tag's shift), each anchor's
scale is the median of its absolute residuals over its last `WINDOW` batches, and the
reference scale is the median of those scales over the
anchors heard: an anchor is suspect when its scale is `RATIO` times the reference and at
least `MIN_EXCESS_M` more (a scale estimated from the data, not a fixed threshold: on a
noisy floor every anchor's scale grows alike). A suspect anchor is cleared when its scale
falls under half way (hysteresis). A suspect's TDoAs are not used; they are still watched.
One tag alone cannot tell an anchor off its survey from a link NLOS for tens of seconds (both
are a persistent error of one anchor's arrivals), so the warning names both.
Anchors become suspect one at a time, the worst first, and the others are judged afresh after
it (while a wrong anchor pulls the tag, its partners look wrong too).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable, Iterable

import numpy as np

WINDOW = 40  # batches per anchor (about 10 s of a tag at the office's 4 Hz)
MIN_SAMPLES = 20  # an anchor in fewer recent batches is not judged
MIN_ANCHORS = 5  # a reference needs this many judged anchors
RATIO = 4.0  # suspect at this many times the anchors' median scale ...
MIN_EXCESS_M = 1.0  # ... and this much above it (m)


class AnchorCheck:
    def __init__(self) -> None:
        self._abs: dict[Hashable, deque[float]] = {}
        self.suspects: dict[Hashable, float] = {}  # anchor -> its scale when last judged
        self.reference_m = 0.0

    def observe(self, anchors: Iterable[Hashable], residual_m: np.ndarray) -> None:
        """One batch: each anchor heard and its residual (m); then judge."""
        for name, r in zip(anchors, np.abs(residual_m).tolist(), strict=True):
            q = self._abs.get(name)
            if q is None:
                q = self._abs[name] = deque(maxlen=WINDOW)
            q.append(r)
        self._judge()

    def _judge(self) -> None:
        scales = {
            name: float(np.median(q)) for name, q in self._abs.items() if len(q) >= MIN_SAMPLES
        }
        if len(scales) < MIN_ANCHORS:
            return
        self.reference_m = float(np.median(list(scales.values())))
        ref = self.reference_m
        for name in sorted(self.suspects, key=str):
            scale = scales.get(name, self.suspects[name])
            if scale < 0.5 * (RATIO * ref + ref) and scale < ref + 0.5 * MIN_EXCESS_M:
                del self.suspects[name]
            else:
                self.suspects[name] = scale
        new = {n: v for n, v in scales.items() if n not in self.suspects}
        if not new:
            return
        worst = max(sorted(new, key=str), key=lambda n: new[n])
        if new[worst] > RATIO * ref and new[worst] > ref + MIN_EXCESS_M:
            # one at a time, the worst: the others' TDoAs were judged with it, so they start
            # afresh without it
            self.suspects[worst] = new[worst]
            for name in new:
                if name != worst:
                    self._abs[name].clear()

    def suspect(self, name: Hashable) -> bool:
        return name in self.suspects

    def describe(self, name: Hashable, label: str) -> str:
        """A warning for a suspect anchor, `label` its name."""
        return (
            f"anchor '{label}': its arrivals are off by {self.suspects[name]:.2f} m (median) "
            f"where the anchors' median is {self.reference_m:.2f} m: off its surveyed "
            "position, or NLOS for a long time; its TDoAs are set aside while it lasts"
        )
