"""NLOS in the range likelihood: a mixture whose share and excess are estimated from the data.

A range's residual r (measured minus predicted distance, of sigma s) is drawn from one of
three components:

- line of sight, r ~ N(0, s^2);
- NLOS, r = e + n with a positive excess e ~ Exp(mean mu) and n ~ N(0, s^2): the
  exponentially modified Gaussian
  f(r) = exp(s^2 / (2 mu^2) - r / mu) Phi(r / s - s / mu) / mu;
- a gross error (or a multipath path far off), uniform over `outlier_width_m`.

A range's weight in the graph is its posterior probability of line of sight (the NLOS
component is near-uninformative about the position, so an NLOS range carries little). None
of the three shares is a threshold: the NLOS share and its mean excess are estimated from
every range's posterior by a streaming EM with exponential forgetting (`forget_s`), from
priors worth `prior_weight` ranges, and each link has its own share on top of the global
one: the posterior mean of its own recent ranges (forgotten over `link_tau_s`), shrunk
towards the global share by `link_prior_weight` ranges. NLOS that persists on a link
(a wall between the two for tens of seconds) so raises that link's prior, and a link's
ranges are suspected as soon as the first of an episode is, not only once each one is far
off; NLOS drawn independently per range leaves every link at the global share.

The streaming step takes each range's posterior once, on arrival, at its link's share. On
typical+gaussian seed 12 that left the global share at 0.08 after 110 s (from its prior
0.25), and the weights pulled towards short ranges meanwhile. So `refit` also iterates
the EM over the recent ranges themselves at the global share (`em_iterations` a round,
each range weighed by its forgetting): 0.03 by 60 s on the same run, and 0.19/0.28/0.29 m
static/walking/hop2 against 0.20/0.29/0.31 (nlos-iid seed 11: 0.37/0.65/0.69 against
0.38/0.67/0.73). On synthetic residuals of one scale the two agree (tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr

from fgloc.core.config import NlosConfig

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
WINDOW_CAP = 16384  # the most recent ranges `refit` iterates over (a bounded cost a round)
WINDOW_FORGETS = 4.0  # ... and none older than this many forgetting times (weight < 2 %)


def log_los(r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """log N(r; 0, s^2)."""
    return -0.5 * (r / s) ** 2 - np.log(s) - LOG_SQRT_2PI


def log_nlos(r: np.ndarray, s: np.ndarray, mu: float) -> np.ndarray:
    """log of the exponentially modified Gaussian: a positive excess of mean `mu` plus
    N(0, s^2) noise."""
    return -math.log(mu) + s**2 / (2.0 * mu**2) - r / mu + log_ndtr(r / s - s / mu)


def posteriors(
    r: np.ndarray, s: np.ndarray, share: np.ndarray, mu: float, outlier: float, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each residual's posterior probabilities of line of sight and of NLOS, under NLOS
    prior `share` (per residual), mean excess `mu` and a gross-error share `outlier` over
    `width` metres."""
    r, s = np.asarray(r, dtype=float), np.maximum(np.asarray(s, dtype=float), 1e-9)
    share = np.clip(np.asarray(share, dtype=float), 0.0, 1.0 - outlier)
    with np.errstate(divide="ignore"):
        terms = np.stack(
            [
                np.log(np.maximum(1.0 - share - outlier, 1e-300)) + log_los(r, s),
                np.log(np.maximum(share, 1e-300)) + log_nlos(r, s, mu),
                np.full_like(r, math.log(max(outlier, 1e-300)) - math.log(width)),
            ]
        )
    p = normalised(terms)
    return p[0], p[1]


def normalised(log_terms: np.ndarray) -> np.ndarray:
    """Posteriors (k x n) from k components' log prior-times-likelihoods of n residuals."""
    p = np.exp(log_terms - log_terms.max(axis=0))
    p /= p.sum(axis=0)
    return p


def nlos_excess_mean(r: np.ndarray, s: np.ndarray, mu: float) -> np.ndarray:
    """E[e | r, NLOS]: the excess given the residual, a normal of mean r - s^2 / mu and
    sigma s truncated to e > 0."""
    m = r - s**2 / mu
    z = m / s
    return m + s * np.exp(-0.5 * z**2 - LOG_SQRT_2PI - log_ndtr(z))


@dataclass
class _Link:
    t: float = -math.inf
    mass: float = 0.0  # forgotten count of ranges
    nlos: float = 0.0  # forgotten sum of their NLOS posteriors


class NlosMixture:
    """The mixture's state: the global NLOS share and mean excess, and each link's share."""

    def __init__(self, config: NlosConfig) -> None:
        self.config = config
        self._t = -math.inf
        self._mass, self._nlos, self._excess = self._priors()
        self._links: dict[tuple[str, str], _Link] = {}
        # the recent ranges (time, residual, sigma), a ring of `WINDOW_CAP`, for `refit`
        self._ring = np.zeros((WINDOW_CAP, 3))
        self._n = 0  # ranges ever observed (the ring's next slot: _n % WINDOW_CAP)
        self._fitted_n = 0  # ... when last refitted

    @property
    def share(self) -> float:
        return self._nlos / self._mass

    @property
    def mean_excess_m(self) -> float:
        return max(self._excess / max(self._nlos, 1e-9), self.config.min_mean_m)

    def link_share(self, a: str, b: str, t: float) -> float:
        """A link's NLOS prior at `t`: its recent ranges' posterior mean, shrunk to the global
        share."""
        link = self._links.get(link_key(a, b))
        cfg, g = self.config, self.share
        if link is None:
            return g
        decay = math.exp(-max(t - link.t, 0.0) / cfg.link_tau_s)
        mass, nlos = link.mass * decay, link.nlos * decay
        return (nlos + cfg.link_prior_weight * g) / (mass + cfg.link_prior_weight)

    def _priors(self) -> tuple[float, float, float]:
        """What the priors are worth in the EM's sums: ranges, NLOS ranges, their excess."""
        cfg = self.config
        nlos = cfg.prior_weight * cfg.prior_share
        return cfg.prior_weight, nlos, nlos * cfg.prior_mean_m

    def refit(self) -> None:
        """`em_iterations` EM iterations for the global share and mean excess over the
        ranges of the last `WINDOW_FORGETS` forgetting times (each weighed by its forgetting
        at the latest range's time, the priors as in the streaming step), from where they
        are; the streaming step goes on from the result. Nothing new since the last: no-op."""
        cfg = self.config
        if self._n == self._fitted_n or cfg.em_iterations == 0:
            return
        self._fitted_n = self._n
        rows = self._ring[: min(self._n, WINDOW_CAP)]
        age = float(rows[:, 0].max()) - rows[:, 0]
        recent = age <= WINDOW_FORGETS * cfg.forget_s
        rows, w = rows[recent], np.exp(-age[recent] / cfg.forget_s)
        r, s = rows[:, 1], rows[:, 2]
        mass0, nlos0, excess0 = self._priors()
        mass = mass0 + float(w.sum())
        share, mu = self.share, self.mean_excess_m
        for _ in range(cfg.em_iterations):
            share_r = np.full(len(r), share)
            _, p_n = posteriors(r, s, share_r, mu, cfg.outlier_share, cfg.outlier_width_m)
            nlos = nlos0 + float(w @ p_n)
            excess = excess0 + float(w @ (p_n * nlos_excess_mean(r, s, mu)))
            share, mu = nlos / mass, max(excess / max(nlos, 1e-9), cfg.min_mean_m)
        self._mass, self._nlos, self._excess = mass, nlos, excess

    def weights(
        self, links: list[tuple[str, str]], t: np.ndarray, r: np.ndarray, s: np.ndarray
    ) -> np.ndarray:
        """Each range's weight (its posterior of line of sight, floored) at the current
        shares; with `node_scale`, each node's line-of-sight residual scale fitted first (EM:
        the posterior-weighted mean square of r / s over the node's ranges, from a prior of
        one worth `scale_prior_weight` ranges), a range taking the larger of its ends' scales,
        so that a walking node's wider residuals are not taken for NLOS and a still one's
        narrow ones keep their power."""
        cfg = self.config
        share = self.link_shares(links, t)
        mu = self.mean_excess_m
        if cfg.node_scale:
            s = s * self._node_scales(links, r, s, share, mu)
        los, _ = posteriors(r, s, share, mu, cfg.outlier_share, cfg.outlier_width_m)
        return np.maximum(los, cfg.min_weight)

    def _node_scales(
        self,
        links: list[tuple[str, str]],
        r: np.ndarray,
        s: np.ndarray,
        share: np.ndarray,
        mu: float,
    ) -> np.ndarray:
        """Each range's line-of-sight scale: the larger of its ends' fitted scales."""
        cfg = self.config
        names = sorted({n for link in links for n in link})
        index = {n: i for i, n in enumerate(names)}
        ia = np.array([index[a] for a, _ in links])
        ib = np.array([index[b] for _, b in links])
        z2 = (r / s) ** 2
        scale = np.ones(len(r))
        for _ in range(3):
            los, _ = posteriors(r, scale * s, share, mu, cfg.outlier_share, cfg.outlier_width_m)
            num = np.bincount(ia, los * z2, len(names)) + np.bincount(ib, los * z2, len(names))
            den = np.bincount(ia, los, len(names)) + np.bincount(ib, los, len(names))
            k = cfg.scale_prior_weight
            node = np.sqrt((num + k) / (den + k))
            scale = np.maximum(node[ia], node[ib])
        return scale

    def link_shares(self, links: list[tuple[str, str]], t: np.ndarray) -> np.ndarray:
        """Each range's link's independent NLOS share, after a refit."""
        self.refit()
        return np.array(
            [self.link_share(a, b, float(ti)) for (a, b), ti in zip(links, t, strict=True)]
        )

    def weight(self, a: str, b: str, t: float, r: float, s: float) -> float:
        return float(self.weights([(a, b)], np.array([t]), np.array([r]), np.array([s]))[0])

    def observe(self, a: str, b: str, t: float, r: float, s: float) -> float:
        """Take one range's residual into the estimates (a streaming EM step); returns its
        weight before it was taken."""
        cfg = self.config
        share = self.link_share(a, b, t)
        mu = self.mean_excess_m
        los, nlos = posteriors(
            np.array([r]),
            np.array([s]),
            np.array([share]),
            mu,
            cfg.outlier_share,
            cfg.outlier_width_m,
        )
        p_n = float(nlos[0])
        self._ring[self._n % WINDOW_CAP] = (t, r, s)
        self._n += 1
        if t > self._t:
            decay = math.exp(-(t - self._t) / cfg.forget_s) if math.isfinite(self._t) else 1.0
            self._t = t
        else:
            decay = 1.0
        # forget towards the prior, not towards nothing
        m0, n0, e0 = self._priors()
        self._mass = m0 + (self._mass - m0) * decay + 1.0
        self._nlos = n0 + (self._nlos - n0) * decay
        self._nlos += p_n
        self._excess = e0 + (self._excess - e0) * decay
        self._excess += p_n * float(nlos_excess_mean(np.array([r]), np.array([s]), mu)[0])
        link = self._links.setdefault(link_key(a, b), _Link())
        keep = math.exp(-max(t - link.t, 0.0) / cfg.link_tau_s) if math.isfinite(link.t) else 0.0
        link.mass, link.nlos, link.t = (
            link.mass * keep + 1.0,
            link.nlos * keep + p_n,
            max(t, link.t),
        )
        return max(float(los[0]), cfg.min_weight)


def link_key(a: str, b: str) -> tuple[str, str]:
    """A link's key, the same either way round."""
    return (a, b) if a <= b else (b, a)
