"""Is a ground beacon where it was surveyed? (fgloc issue 24: an anchor 3 m off its
surveyed position must be detected and reported.)

An anchor surveyed at `a + e` instead of `a` makes a node at `p` range `|p - a|` where the
graph predicts `|p - (a + e)|`: the innovation is `u . e` to first order, `u` the unit vector
from the surveyed anchor to the node. As the UAV flies past, `u` turns, so over a window each
anchor's innovations are fitted (robustly, Huber, on their own sigmas) by an offset `e`
(horizontal; the height of a beacon below a UAV is not observable this way) and a common
excess `c` (what a link NLOS for a long time gives: positive, the same from every side).
The offset is estimated with its covariance (the fit's, its scale estimated from the
residuals); an anchor is reported when its offset is significant (`LEVEL`, chi-square of
2 dof) and the largest of the anchors', by `RATIO` over the median of the others' (while a
wrong anchor pulls the UAV, the others' offsets grow too, never as much; so one suspect at a
time: a second is judged once the first clears). It is reported in
the anchor's status (`checks.anchor_offset`: the offset, its sigma, the excess), and cleared
when its chi-square falls under half the level.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches

WINDOW_S = 30.0  # the innovations an anchor's offset is fitted over
EVERY_S = 2.0  # how often the anchors are judged
MIN_SAMPLES = 40  # fewer ranges to an anchor in the window: not judged
MIN_ANCHORS = 3  # judged against the others: at least this many anchors fitted
LEVEL = 60.0  # chi-square (2 dof) of a significant offset
RATIO = 3.0  # the suspect's offset over the median of the others'
HUBER_K = 1.5


@dataclass(frozen=True)
class Offset:
    """One anchor's fitted offset (m, world x, y), its covariance, and the common excess (m)."""

    world_e: np.ndarray
    cov: np.ndarray
    excess_m: float
    samples: int

    @property
    def chi2(self) -> float:
        return float(self.world_e @ np.linalg.solve(self.cov, self.world_e))

    @property
    def size_m(self) -> float:
        return float(np.linalg.norm(self.world_e))


class AnchorOffsets:
    def __init__(self) -> None:
        # anchor -> (t, unit xy from the anchor to the node, innovation, its sigma)
        self._seen: dict[str, deque[tuple[float, np.ndarray, float, float]]] = {}
        self._judged_t = -np.inf
        self.suspects: dict[str, Offset] = {}

    def observe(
        self, anchor: str, t: float, world_u: np.ndarray, innovation: float, sigma: float
    ) -> None:
        """A range from a tracked node to `anchor`: its innovation, its sigma, and the unit
        vector from the surveyed anchor to the node's prediction."""
        q = self._seen.setdefault(anchor, deque())
        q.append((t, np.asarray(world_u[:2], float), innovation, sigma))
        while q and elapsed_exceeds(q[0][0], t, WINDOW_S):
            q.popleft()

    def due(self, t: float) -> bool:
        if not elapsed_reaches(self._judged_t, t, EVERY_S):
            return False
        self._judged_t = t
        return True

    def judge(self) -> dict[str, Offset]:
        """Every anchor's offset, fitted afresh; the suspects updated. Returns the anchors
        newly suspect."""
        fits = {a: f for a in sorted(self._seen) if (f := fit_offset(self._seen[a])) is not None}
        for name in list(self.suspects):
            if name in fits and fits[name].chi2 < 0.5 * LEVEL:
                del self.suspects[name]
            elif name in fits:
                self.suspects[name] = fits[name]
        if len(fits) < MIN_ANCHORS:
            return {}
        new = {}
        free = {a: f for a, f in fits.items() if a not in self.suspects}
        # one at a time: beside a suspect, the anchors its error pulled the UAV off look
        # offset too (two wrong anchors among four are not told apart from each other)
        if free and not self.suspects:
            worst = max(sorted(free), key=lambda a: free[a].size_m)
            others = [f.size_m for a, f in fits.items() if a != worst]
            f = free[worst]
            if f.chi2 > LEVEL and f.size_m > RATIO * float(np.median(others)):
                self.suspects[worst] = new[worst] = f
        return new


def fit_offset(seen: deque[tuple[float, np.ndarray, float, float]]) -> Offset | None:
    """The robust fit of innovation = c + u . e over the window (None: too few ranges, or
    directions too alike to tell an offset from an excess)."""
    if len(seen) < MIN_SAMPLES:
        return None
    a = np.array([[1.0, *u] for _, u, _, _ in seen])
    y = np.array([v for _, _, v, _ in seen])
    s = np.array([max(sg, 1e-3) for *_, sg in seen])
    w = np.ones(len(y))
    x = np.zeros(3)
    for _ in range(5):
        sw = np.sqrt(w) / s
        x, *_ = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)
        z = np.abs(y - a @ x) / s
        w = np.where(z <= HUBER_K, 1.0, HUBER_K / np.maximum(z, 1e-12))
    info = (a * (w / s**2)[:, None]).T @ a
    if np.linalg.cond(info) > 1e6:
        return None
    z = (y - a @ x) / s
    scale = max(1.4826 * float(np.median(np.abs(z - np.median(z)))), 1.0)
    cov = np.linalg.inv(info)[1:, 1:] * scale**2
    return Offset(x[1:], cov, float(x[0]), len(y))


def describe(anchor: str, f: Offset) -> str:
    """`e` is the survey's error (surveyed minus true): the ranges put the anchor at -e."""
    dx, dy = -f.world_e
    return (
        f"anchor '{anchor}': its ranges put it ({dx:+.1f}, {dy:+.1f}) m (sigma "
        f"{sigma_m(f):.1f} m) from its surveyed position (chi-square {f.chi2:.0f}): check its "
        "survey"
    )


def sigma_m(f: Offset) -> float:
    return float(np.sqrt(np.trace(f.cov) / 2.0))


def report(anchor: str, f: Offset, t: float, count: int) -> dict[str, object]:
    """The anchor's `checks.anchor_offset` in its status."""
    return {
        "t": round(t, 3),
        "count": count,
        "survey_error_m": [round(float(v), 2) for v in f.world_e],
        "sigma_m": round(sigma_m(f), 2),
        "excess_m": round(f.excess_m, 2),
        "reason": describe(anchor, f),
    }
