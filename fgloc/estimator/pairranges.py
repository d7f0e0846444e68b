"""The ranges between two anchors, summarised: a bounded sample per pair, and its
line-of-sight level under the same NLOS mixture the online estimator weighs ranges by
(`fgloc.estimator.nlos`): N(d, s^2), a positive excess of mean mu on a share w, gross errors
uniform over 20 m. NLOS only lengthens a range, so a pair's median is too long by about the
share times the excess; the mixture's level is not.

`los_level` fits d with the rest, each pair on its own. (Taking d from the survey's geometry
in the E step instead, and iterating, was measured on an uncommitted variant and lost:
`fgloc bench survey`, seeds 2-4, clean/typical/harsh, heights given, the median run's 3-D
median error 0.031 -> 0.040 m, and the share of anchors inside their 95 % ellipsoid 93 ->
39 % on average over the 36 runs: the geometry's errors feed back into the levels and their
counts.)
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fgloc.estimator.nlos import nlos_excess_mean, posteriors

MAD_TO_SIGMA = 1.4826
SAMPLES_PER_PAIR = 512  # the bounded sample of one pair's ranges
OUTLIER_SHARE = 0.01  # a pair's gross errors, over ...
OUTLIER_WIDTH_M = 20.0
EM_ITERATIONS = 30
MIN_SIGMA_M = 1e-3


@dataclass(frozen=True)
class Mixture:
    """One pair's mixture: the noise sigma, the NLOS share and its mean excess."""

    sigma_m: float
    share: float
    mean_excess_m: float


@dataclass(frozen=True)
class PairRange:
    """The ranges of one pair of anchors: its level (the mixture's, or the median), spread
    (a sigma), how many ranges that is worth, and (for the mixture) its sample, the mixture
    and how many ranges the pair had."""

    a: str
    b: str
    range_m: float
    spread_m: float
    count: int
    samples: np.ndarray | None = field(default=None, compare=False, repr=False)
    mixture: Mixture | None = field(default=None, compare=False)
    seen: int = 0


@dataclass
class _Sample:
    values: list[float] = field(default_factory=list)
    seen: int = 0


class RangeTable:
    """The ranges between anchors, per unordered pair, each pair a uniform sample of at most
    `per_pair` of its ranges (reservoir sampling, seeded: the same log gives the same
    table)."""

    def __init__(self, per_pair: int = SAMPLES_PER_PAIR, seed: int = 0) -> None:
        self.per_pair = per_pair
        self._rng = np.random.default_rng(seed)
        self._pairs: dict[tuple[str, str], _Sample] = {}

    def add(self, a: str, b: str, range_m: float) -> bool:
        """One range; False (not kept) for a pair of one node with itself or a non-finite or
        negative range."""
        if a == b or not np.isfinite(range_m) or range_m < 0.0:
            return False
        key = (a, b) if a < b else (b, a)
        s = self._pairs.setdefault(key, _Sample())
        s.seen += 1
        if len(s.values) < self.per_pair:
            s.values.append(float(range_m))
        else:
            j = int(self._rng.integers(0, s.seen))
            if j < self.per_pair:
                s.values[j] = float(range_m)
        return True

    @property
    def size(self) -> int:
        """How many pairs the table holds."""
        return len(self._pairs)

    def has(self, a: str, b: str) -> bool:
        return ((a, b) if a < b else (b, a)) in self._pairs

    def ids(self) -> set[str]:
        return {n for pair in self._pairs for n in pair}

    def pairs(self, among: Iterable[str] | None = None, mixture: bool = True) -> list[PairRange]:
        """Every pair's summary in sorted order (only pairs of ids in `among`, if given): its
        line-of-sight level by the mixture (`los_level`), or (`mixture=False`) its median."""
        keep = None if among is None else set(among)
        out = []
        for (a, b), s in sorted(self._pairs.items()):
            if keep is not None and (a not in keep or b not in keep):
                continue
            v = np.asarray(s.values)
            if mixture:
                level, mix, n_eff = los_level(v)
                count = max(round(n_eff * s.seen / len(v)), 1)
                out.append(PairRange(a, b, level, mix.sigma_m, count, v, mix, s.seen))
                continue
            med = float(np.median(v))
            spread = MAD_TO_SIGMA * float(np.median(np.abs(v - med)))
            out.append(PairRange(a, b, med, spread, s.seen))
        return out


def _step(v: np.ndarray, d: float, mix: Mixture) -> tuple[float, Mixture, float]:
    """One EM iteration at level `d`: the level the samples then say, the refitted mixture,
    and the samples' line-of-sight weight."""
    r = v - d
    s = np.full_like(r, mix.sigma_m)
    p_los, p_nlos = posteriors(
        r, s, np.full_like(r, mix.share), mix.mean_excess_m, OUTLIER_SHARE, OUTLIER_WIDTH_M
    )
    excess = np.maximum(nlos_excess_mean(r, s, mix.mean_excess_m), 0.0)
    level = float(np.sum(p_los * v + p_nlos * (v - excess)) / max(np.sum(p_los + p_nlos), 1e-12))
    r = v - level
    sigma = max(float(np.sqrt(np.sum(p_los * r**2) / max(np.sum(p_los), 1e-12))), MIN_SIGMA_M)
    share = float(np.clip(np.mean(p_nlos), 1e-3, 0.95))
    # an excess of mean below twice the noise cannot be told from it: the mixture would take
    # the noise's upper tail for NLOS and the level low (by 0.3 sigma, with no NLOS at all)
    mean = max(float(np.sum(p_nlos * excess) / max(np.sum(p_nlos), 1e-12)), 2.0 * sigma, 0.01)
    return level, Mixture(sigma, share, mean), float(np.sum(p_los))


def los_level(values: np.ndarray, iterations: int = EM_ITERATIONS) -> tuple[float, Mixture, float]:
    """A pair's line-of-sight range from its samples alone, by EM from the lower half's
    median: (level, mixture, the samples' line-of-sight weight)."""
    v = np.sort(np.asarray(values, dtype=float))
    if len(v) < 3 or float(v[-1] - v[0]) < MIN_SIGMA_M:  # too few, or all one value
        return float(np.median(v)), Mixture(MIN_SIGMA_M, 1e-3, 0.01), float(len(v))
    low = v[: max(len(v) // 2, 2)]
    d = float(np.median(low))
    s = max(MAD_TO_SIGMA * float(np.median(np.abs(low - d))), MIN_SIGMA_M)
    mix, n_eff = Mixture(s, 0.3, max(3.0 * s, 0.05)), float(len(v))
    for _ in range(iterations):
        d, mix, n_eff = _step(v, d, mix)
    return max(d, 0.0), mix, n_eff
