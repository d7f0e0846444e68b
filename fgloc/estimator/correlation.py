"""How correlated in time a node's range errors are, from its residuals, and what that does
to its covariance.

The graph treats every range as independent. Indoors they are not: an NLOS excess lasts as
long as the wall stays between the two ends (seconds, many ranges), and a fit to ranges
whose errors move together is no better than a fit to far fewer. For errors that follow a
first-order autoregression with lag-one correlation rho, the variance of an average is
larger than the independent one by (1 + rho) / (1 - rho) (the effective sample size). Per
link, rho is estimated from consecutive post-solve residuals (exponentially weighted), and
a node's reported covariance is scaled by the factor of its links, weighted by how many
ranges each had. The estimates themselves do not change: only what they claim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALPHA = 0.02  # weight of the newest residual pair: a memory of about 50 ranges a link
MAX_RHO = 0.9  # a factor of 19 at most
MIN_PAIRS = 20  # residual pairs of a link before its rho is believed


@dataclass
class _Link:
    last_z: float
    zz: float = 0.0  # E[z_t z_{t-1}]
    z2: float = 1.0  # E[z^2]
    pairs: int = 0

    @property
    def rho(self) -> float:
        if self.pairs < MIN_PAIRS or self.z2 <= 0.0:
            return 0.0
        return min(max(self.zz / self.z2, 0.0), MAX_RHO)


class ResidualCorrelation:
    """Per-link lag-one correlation of normalised residuals; per-node variance factor."""

    def __init__(self, kernel_k: float) -> None:
        self.kernel_k = kernel_k  # residuals are clipped here: an outlier is not a trend
        self._links: dict[tuple[str, str], _Link] = {}
        self._node_links: dict[str, set[tuple[str, str]]] = {}

    def observe(self, a: str, b: str, residual_m: float, sigma_m: float) -> None:
        z = max(-self.kernel_k, min(self.kernel_k, residual_m / sigma_m))
        key = (a, b) if a <= b else (b, a)
        link = self._links.get(key)
        if link is None:
            self._links[key] = _Link(z, z2=z * z)
            for n in (a, b):
                self._node_links.setdefault(n, set()).add(key)
            return
        link.zz += ALPHA * (z * link.last_z - link.zz)
        link.z2 += ALPHA * (z * z - link.z2)
        link.last_z = z
        link.pairs += 1

    def variance_factor(self, node_id: str) -> float:
        """(1 + rho) / (1 - rho) over the node's links, weighted by their ranges."""
        # in sorted order: a set's follows the string hash, and a sum's last bits its order
        links = [self._links[k] for k in sorted(self._node_links.get(node_id, ()))]
        weight = sum(link.pairs for link in links)
        if weight == 0:
            return 1.0
        return sum(link.pairs * (1 + link.rho) / (1 - link.rho) for link in links) / weight


REFRESH = 5  # updates between recomputations of the variance factor


class PairCorrelation:
    """Lag-one correlation of each pair's normalised residuals, vectorised over the pairs of
    one update (the arithmetic of `ResidualCorrelation`; PnPLoc's tag filter, per anchor
    pair)."""

    def __init__(self, kernel_k: float) -> None:
        self.kernel_k = kernel_k
        self.slot: dict[int, int] = {}
        self.last = np.zeros(0)
        self.zz = np.zeros(0)
        self.z2 = np.zeros(0)
        self.pairs = np.zeros(0, dtype=int)
        self._calls = 0
        self._factor: float | None = None

    def observe(self, pair_keys: np.ndarray, z: np.ndarray) -> None:
        # a pair twice in one update (it spanned two rounds) counts once: its last residual
        keys, z = pair_keys, np.clip(z, -self.kernel_k, self.kernel_k)
        slot = self.slot
        new = [k for k in dict.fromkeys(keys.tolist()) if k not in slot]
        for k in new:
            slot[k] = len(slot)
        if new:
            grow = len(new)
            self.last = np.concatenate([self.last, np.full(grow, np.nan)])
            self.zz = np.concatenate([self.zz, np.zeros(grow)])
            self.z2 = np.concatenate([self.z2, np.ones(grow)])
            self.pairs = np.concatenate([self.pairs, np.zeros(grow, dtype=int)])
        idx = np.array([slot[k] for k in keys.tolist()])
        seen = ~np.isnan(self.last[idx])
        i, zi = idx[seen], z[seen]
        self.zz[i] += ALPHA * (zi * self.last[i] - self.zz[i])
        self.z2[i] += ALPHA * (zi * zi - self.z2[i])
        self.pairs[i] += 1
        first_time = idx[~seen]
        self.z2[first_time] = z[~seen] ** 2
        self.last[idx] = z

    def variance_factor(self) -> float:
        """(1 + rho) / (1 - rho) over the pairs, weighted by their residuals; recomputed
        every `REFRESH` updates (it moves by `ALPHA` an update)."""
        self._calls += 1
        if self._calls % REFRESH == 1 or self._factor is None:
            self._factor = self._compute()
        return self._factor

    def _compute(self) -> float:
        weight = self.pairs.sum()
        if weight == 0:
            return 1.0
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = np.where(
                (self.pairs >= MIN_PAIRS) & (self.z2 > 0),
                np.clip(self.zz / self.z2, 0, MAX_RHO),
                0.0,
            )
        return float(np.sum(self.pairs * (1 + rho) / (1 - rho)) / weight)
