"""NLOS that persists on a link, as a quantity estimated per link: a positive excess that
wanders in time (Gauss-Markov), taken off the link's ranges before they go into the graph.

A range's residual at the estimate is r = b(t) + c + n: `b` the link's persistent excess (a
wall between the two for as long as neither moves past it), `c` what its ends' own position
errors put on the predicted distance (common to the link's ranges in the window, of the
variance `spread` their marginals give), `n` the range's own error. `b` is a Gauss-Markov
process (an Ornstein-Uhlenbeck Gaussian process, time constant `tau_s`) of stationary sigma
`sigma_m`; given a link's ranges in the window, each of variance s^2 / w (its own sigma over
its weight), its posterior at each range is the GP's, its mean clipped at zero. The
common term is what keeps a node that entered badly from calling its own error an excess:
without it, in `tests/test_nlos_mixture.py`'s nlos-iid run (seed 4, fixed rounds, 40 s) the
hop1 static median went from 0.37 to 1.88 m, some nodes tens of metres off.

A range's posterior splits four ways: line of sight, line of sight plus its link's excess,
independent NLOS (the mixture's component and share, `fgloc.estimator.nlos`), a gross error.
Its weight is its posterior of either kind of line of sight; its offset the excess that
posterior expects; its sigma sqrt(s^2 + var b) for that share.

Neither `sigma_m` nor the share of ranges with an excess is a threshold: both are fitted to
the data (empirical Bayes, an EM step a round, from priors worth `prior_weight` ranges). On
noise without persistent excess, with the ends' term, the share falls and the offsets with
it; without that term it can rise on pure noise, since a range's posterior of its link's
excess includes the range itself (a leave-one-out predictive would not: not done).

The offsets of one link's ranges share the error of `b`; that correlation is not in the graph
(each range is its own factor), so its covariance is too small by what `var b` leaves out.
"""

from __future__ import annotations

import math

import numpy as np

from fgloc.core.config import NlosConfig
from fgloc.estimator.nlos import link_key, log_los, log_nlos, normalised

VARIANCE_FLOOR_M2 = 1e-8
MAX_LINK_RANGES = 256  # a link's GP is fitted on at most this many of its ranges a round
MAX_STACK = 16  # ... and at most this many links of one size solved at once (bounded memory)
FORGET_TAUS = 20.0  # a link unheard for this many time constants is forgotten
GROSS_SIGMAS = 10.0  # a residual this many sigmas off does not inform its link's excess


class LinkExcess:
    """Every link's persistent excess: its last posterior, and the fitted prior sigma."""

    def __init__(self, config: NlosConfig) -> None:
        self.tau_s = config.excess_tau_s
        self.prior_var = config.excess_prior_sigma_m**2
        self.prior_weight = config.excess_prior_weight
        self.var = self.prior_var  # the fitted stationary variance of `b`
        self.prior_share = config.excess_prior_share
        self.share = self.prior_share  # the fitted share of ranges with their link's excess
        # each link's (time, offset, variance) at its newest range in the window
        self._last: dict[tuple[str, str], tuple[float, float, float]] = {}

    @property
    def sigma_m(self) -> float:
        """The fitted stationary sigma of a link's excess (m)."""
        return math.sqrt(self.var)

    def predict(self, a: str, b: str, t: float) -> tuple[float, float]:
        """A link's excess at `t` (mean, variance) from its last posterior, decayed towards
        the prior (none yet: 0 and the prior's variance)."""
        last = self._last.get(link_key(a, b))
        if last is None:
            return 0.0, self.var
        t0, mean, var = last
        phi = math.exp(-abs(t - t0) / self.tau_s)
        return max(phi * mean, 0.0), phi**2 * var + (1.0 - phi**2) * self.var

    def weigh(
        self,
        links: list[tuple[str, str]],
        t: np.ndarray,
        r: np.ndarray,
        s: np.ndarray,
        spread: np.ndarray,
        share: np.ndarray,
        mu: float,
        outlier: float,
        width: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each range's weight, offset and sigma in the graph, from its residual `r`
        (measured minus predicted, no offset), sigma `s`, the variance `spread` its ends' own
        uncertainty puts on its predicted distance, its link's independent NLOS share
        `share`, the mixture's mean excess `mu` and its gross errors (`outlier` over
        `width` m): the four-way posterior of line of sight, the link's persistent excess,
        independent NLOS and a gross error, with each link's excess fitted to its ranges
        (twice: on all but the gross errors, then on those its posterior gives it)."""
        n = len(r)
        if n == 0:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        keys = [link_key(a, b) for a, b in links]
        groups: dict[tuple[str, str], list[int]] = {}
        for i, key in enumerate(keys):
            groups.setdefault(key, []).append(i)
        ordered = [np.array(groups[key]) for key in sorted(groups)]
        finite = np.isfinite(r)  # a residual that is not a number informs nothing
        r = np.where(finite, r, 0.0)
        gross = ~finite | (np.abs(r) > GROSS_SIGMAS * np.maximum(s, 1e-9))
        given = np.where(gross, 0.0, 1.0)
        for _ in range(2):
            mean, var = self._posterior(ordered, t, r, s, given, spread)
            post = self._components(r, s, mean, var, share, mu, outlier, width)
            given = post[1]
        p_los, p_pers = post[0] * finite, post[1] * finite
        informative = np.maximum(p_los + p_pers, 1e-12)
        offset = p_pers * mean / informative
        sigma = np.sqrt(s**2 + p_pers * var / informative)
        # EM for the share and the excess's sigma, from their priors, a step a round
        k0 = self.prior_weight
        mass = float(p_pers.sum())
        second = float(p_pers @ (mean**2 + var))
        if math.isfinite(mass) and math.isfinite(second):
            self.share = (k0 * self.prior_share + mass) / (k0 + n)
            self.var = max(
                (k0 * self.prior_share * self.prior_var + second) / (k0 * self.prior_share + mass),
                VARIANCE_FLOOR_M2,
            )
        for idx in ordered:
            newest = idx[int(np.argmax(t[idx]))]
            self._last[keys[newest]] = (float(t[newest]), float(offset[newest]), float(var[newest]))
        # a link not heard for FORGET_TAUS time constants has nothing left to predict
        now = max(v[0] for v in self._last.values())
        gone = [k for k, v in self._last.items() if now - v[0] > FORGET_TAUS * self.tau_s]
        for key in gone:
            del self._last[key]
        return informative, offset, sigma

    def _posterior(
        self,
        ordered: list[np.ndarray],
        t: np.ndarray,
        r: np.ndarray,
        s: np.ndarray,
        w: np.ndarray,
        spread: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each link's excess at each of its ranges (the GP posterior's mean clipped at zero,
        and its variance), each range of variance s^2 / w. Links of like size are solved
        together (stacked, padded with uncoupled unit rows); a link with more than
        `MAX_LINK_RANGES` in the window is fitted on every k-th of them and interpolated."""
        mean, var = np.zeros(len(r)), np.full(len(r), self.var)
        noise = s**2 / np.maximum(w, 1e-6)
        fits = [idx[:: -(-len(idx) // MAX_LINK_RANGES)] for idx in ordered]
        buckets: dict[int, list[int]] = {}
        for j, idx in enumerate(fits):
            buckets.setdefault(1 << max(len(idx) - 1, 0).bit_length(), []).append(j)
        stacks = [
            (size, buckets[size][i : i + MAX_STACK])
            for size in sorted(buckets)
            for i in range(0, len(buckets[size]), MAX_STACK)
        ]
        for size, links in stacks:
            tk = np.zeros((len(links), size))
            rk, nk = np.zeros_like(tk), np.ones_like(tk)
            live = np.zeros_like(tk, dtype=bool)
            common = np.zeros(len(links))
            for row, j in enumerate(links):
                idx = fits[j]
                tk[row, : len(idx)], rk[row, : len(idx)] = t[idx], r[idx]
                nk[row, : len(idx)], live[row, : len(idx)] = noise[idx], True
                common[row] = float(np.mean(spread[idx]))
            both = live[:, :, None] & live[:, None, :]
            k = self.var * np.exp(-np.abs(tk[:, :, None] - tk[:, None, :]) / self.tau_s) * both
            c = k + nk[:, :, None] * np.eye(size) + common[:, None, None] * both
            x = np.linalg.solve(c, np.concatenate([rk[:, :, None], k], axis=2))
            m = np.einsum("lij,lj->li", k, x[:, :, 0])
            v = self.var - np.einsum("lij,lji->li", k, x[:, :, 1:])
            for row, j in enumerate(links):
                idx, fit = ordered[j], fits[j]
                mk, vk = m[row, : len(fit)], v[row, : len(fit)]
                if len(fit) < len(idx):
                    order = np.argsort(t[fit], kind="stable")
                    tf = t[fit][order]
                    mk, vk = np.interp(t[idx], tf, mk[order]), np.interp(t[idx], tf, vk[order])
                mean[idx] = np.maximum(mk, 0.0)
                var[idx] = np.maximum(vk, VARIANCE_FLOOR_M2)
        return mean, var

    def _components(
        self,
        r: np.ndarray,
        s: np.ndarray,
        mean: np.ndarray,
        var: np.ndarray,
        share: np.ndarray,
        mu: float,
        outlier: float,
        width: float,
    ) -> np.ndarray:
        """Posteriors (4 x n) of line of sight, the link's excess, independent NLOS, gross."""
        s = np.maximum(s, 1e-9)
        pers = self.share
        los = np.maximum(1.0 - share - pers - outlier, 1e-6)
        terms = np.stack(
            [
                np.log(los) + log_los(r, s),
                math.log(pers) + log_los(r - mean, np.sqrt(s**2 + var)),
                np.log(np.maximum(share, 1e-300)) + log_nlos(r, s, mu),
                np.full_like(r, math.log(outlier) - math.log(width)),
            ]
        )
        return normalised(terms)
