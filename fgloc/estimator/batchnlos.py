"""NLOS as a mixture in a batch: the online tracker's likelihood (`nlos.py`: line of sight,
a positive exponential excess, a uniform gross error) fitted by EM to every residual of a
solution at once, each link's NLOS share following its own ranges in time.

Given the residuals r (measured minus predicted, bias included) and sigmas s of a solved
graph, EM alternates each range's posteriors with

- the global NLOS share and mean excess, from the posteriors and the priors of
  `nlos.prior_share` / `nlos.prior_mean_m` worth `nlos.prior_weight` ranges;
- each range's prior share: the NLOS posteriors of its link's other ranges within
  `nlos.link_tau_s` of it, shrunk to the global share as if that were
  `nlos.link_prior_weight` ranges. NLOS that persists on a link (an episode behind a wall)
  raises its neighbours' prior; NLOS drawn independently per range leaves each at the
  global share.

A range's weight is its posterior of line of sight (at least `nlos.min_weight`): the graph
solves again with each range's sigma over the root of its weight, and the mixture is fitted
again, a few rounds. Nothing is thresholded: a range is as much NLOS as its posterior says.
The fit's negative log-likelihood of the residuals is what compares two solutions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fgloc.core.config import NlosConfig
from fgloc.estimator.nlos import log_los, log_nlos, nlos_excess_mean

EM_ITERATIONS = 20
EM_SETTLED = 1e-4  # the global share and mean excess moving less than this: settled


@dataclass(frozen=True)
class MixtureFit:
    weights: np.ndarray  # each range's weight in the graph (its line-of-sight posterior)
    p_nlos: np.ndarray  # each range's NLOS posterior
    share: float  # the global NLOS share
    mean_excess_m: float
    nll: float  # the residuals' negative log-likelihood under the fitted mixture


def _terms(
    r: np.ndarray, s: np.ndarray, share: np.ndarray, mu: float, cfg: NlosConfig
) -> np.ndarray:
    out = cfg.outlier_share
    share = np.clip(share, 1e-9, 1.0 - out - 1e-9)
    return np.stack(
        [
            np.log(1.0 - share - out) + log_los(r, s),
            np.log(share) + log_nlos(r, s, mu),
            np.full_like(r, math.log(out) - math.log(cfg.outlier_width_m)),
        ]
    )


def link_shares(
    p_nlos: np.ndarray, link: np.ndarray, t: np.ndarray, share: float, cfg: NlosConfig
) -> np.ndarray:
    """Each range's prior NLOS share: its link's other ranges within `link_tau_s`, their
    posteriors' sum shrunk to `share` by `link_prior_weight` ranges."""
    out = np.full(len(p_nlos), share)
    w0 = cfg.link_prior_weight
    for j in np.unique(link).tolist():
        idx = np.flatnonzero(link == j)
        tj = t[idx]
        order = np.argsort(tj, kind="stable")
        idx, tj = idx[order], tj[order]
        csum = np.concatenate([[0.0], np.cumsum(p_nlos[idx])])
        lo = np.searchsorted(tj, tj - cfg.link_tau_s, side="left")
        hi = np.searchsorted(tj, tj + cfg.link_tau_s, side="right")
        mass = csum[hi] - csum[lo] - p_nlos[idx]
        count = (hi - lo - 1).astype(float)
        out[idx] = (mass + w0 * share) / (count + w0)
    return out


def fit_mixture(
    r: np.ndarray, s: np.ndarray, link: np.ndarray, t: np.ndarray, cfg: NlosConfig
) -> MixtureFit:
    """The mixture fitted to residuals `r` of sigmas `s` on links `link` at times `t`."""
    n = len(r)
    share, mu = cfg.prior_share, cfg.prior_mean_m
    prior = np.full(n, share)
    for _ in range(EM_ITERATIONS):
        terms = _terms(r, s, prior, mu, cfg)
        post = np.exp(terms - terms.max(axis=0))
        post /= post.sum(axis=0)
        p_nlos = post[1]
        new_share = (p_nlos.sum() + cfg.prior_weight * cfg.prior_share) / (n + cfg.prior_weight)
        excess = nlos_excess_mean(r, s, mu)
        new_mu = (np.sum(p_nlos * excess) + cfg.prior_weight * cfg.prior_mean_m) / (
            p_nlos.sum() + cfg.prior_weight
        )
        new_mu = max(float(new_mu), cfg.min_mean_m)
        settled = abs(new_share - share) < EM_SETTLED and abs(new_mu - mu) < EM_SETTLED
        share, mu = float(new_share), new_mu
        prior = link_shares(p_nlos, link, t, share, cfg)
        if settled:
            break
    terms = _terms(r, s, prior, mu, cfg)
    top = terms.max(axis=0)
    log_f = top + np.log(np.exp(terms - top).sum(axis=0))
    post = np.exp(terms - log_f)
    weights = np.maximum(post[0], cfg.min_weight)
    return MixtureFit(weights, post[1], share, mu, float(-np.sum(log_f)))
