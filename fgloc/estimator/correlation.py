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
        links = [self._links[k] for k in self._node_links.get(node_id, ())]
        weight = sum(link.pairs for link in links)
        if weight == 0:
            return 1.0
        return sum(link.pairs * (1 + link.rho) / (1 - link.rho) for link in links) / weight
