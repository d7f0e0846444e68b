"""Which anchors' arrivals are wrong in a tag's recent TDoAs (fgloc issue 24).

A TDoA between anchors a and b is the difference of the tag's arrivals from b and from a, and
what is wrong with an arrival (an NLOS excess, a late or early first path) is wrong in every
TDoA with that anchor. A robust loss on each TDoA cannot tell which end is wrong: the error
of one anchor spreads over every pair it is in. Here the TDoAs' innovations are taken back
to the anchors:

1. the pseudo-range innovation of each anchor heard, up to one common constant: the least
   squares `s` of `s_b - s_a = innovation` over the pairs heard;
2. a robust fit of `s_X = q_X · dp + c + e_X` (the tag's horizontal shift `dp` through each
   anchor's direction `q_X`, the common constant `c`): iteratively reweighted, Cauchy on
   the anchor's residual `e_X` at the arrival's sigma, the error scale estimated from the
   residuals (never below the declared sigma);
3. each anchor's weight is the Cauchy weight of its residual; a TDoA's is the product of its
   ends'.

With fewer than `MIN_ANCHORS` anchors there is no redundancy to tell them apart, and every
weight is 1. Pure numpy, one call per batch of TDoAs; both online engines use it.
"""

from __future__ import annotations

import numpy as np

MIN_ANCHORS = 5  # three unknowns (dp, c): two anchors of redundancy at least
CAUCHY_C = 2.385  # the Cauchy kernel's width in sigmas (95 % efficiency under Gaussian noise)
IRLS_STEPS = 6


def anchor_weights(
    ia: np.ndarray,
    ib: np.ndarray,
    innovation_m: np.ndarray,
    q_xy: np.ndarray,
    sigma_m: float,
) -> np.ndarray:
    """Per TDoA (ends `ia`, `ib`, integer anchor indices; `innovation_m` measured minus
    predicted), the product of its ends' weights in [0, 1]. `q_xy` (n_anchors x 2, indexed
    like `ia`) is each anchor's range gradient w.r.t. the tag's horizontal position (minus
    the unit vector towards it); `sigma_m` an arrival's declared sigma."""
    fit = anchor_residuals(ia, ib, innovation_m, q_xy, sigma_m)
    if fit is None:
        return np.ones(len(innovation_m))
    _, _, w, la, lb = fit
    return w[la] * w[lb]


def anchor_residuals(
    ia: np.ndarray,
    ib: np.ndarray,
    innovation_m: np.ndarray,
    q_xy: np.ndarray,
    sigma_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The anchors heard, each one's residual `e_X` (m) and weight after the robust fit,
    and each TDoA's ends as positions in the first; None with too few anchors."""
    fit = _robust_fit(ia, ib, innovation_m, q_xy, sigma_m)
    if fit is None:
        return None
    heard, e, w, la, lb, _, _ = fit
    return heard, e, w, la, lb


def robust_shift(
    ia: np.ndarray,
    ib: np.ndarray,
    innovation_m: np.ndarray,
    q_xy: np.ndarray,
    sigma_m: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The tag's horizontal shift `dp` the robust fit finds and its covariance (at the
    residuals' scale, through the anchors' weights); None with too few anchors."""
    fit = _robust_fit(ia, ib, innovation_m, q_xy, sigma_m)
    if fit is None:
        return None
    *_, theta, cov = fit
    return theta[:2], cov[:2, :2]


def _robust_fit(
    ia: np.ndarray,
    ib: np.ndarray,
    innovation_m: np.ndarray,
    q_xy: np.ndarray,
    sigma_m: float,
) -> (
    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
):
    """Steps 1 and 2: the anchors heard, their residuals and weights, the TDoAs' ends as
    positions among them, the fit (dp, c) and its covariance."""
    n = len(innovation_m)
    if n == 0:
        return None
    heard, local = np.unique(np.concatenate([ia, ib]), return_inverse=True)
    m = len(heard)
    if m < MIN_ANCHORS:
        return None
    la, lb = local[:n], local[n:]
    D = np.zeros((n, m))
    D[np.arange(n), lb] += 1.0
    D[np.arange(n), la] -= 1.0
    s = np.linalg.lstsq(D, innovation_m, rcond=None)[0]  # each anchor's, up to a constant
    A = np.hstack([q_xy[heard], np.ones((m, 1))])
    w = np.ones(m)
    scale = sigma_m
    for _ in range(IRLS_STEPS):
        sw = np.sqrt(w)
        theta = np.linalg.lstsq(A * sw[:, None], s * sw, rcond=None)[0]
        e = s - A @ theta
        # the scale from the residuals (MAD about zero), never below the declared sigma
        scale = max(sigma_m, 1.4826 * float(np.median(np.abs(e))))
        w = 1.0 / (1.0 + (e / (CAUCHY_C * scale)) ** 2)
    cov = scale**2 * np.linalg.pinv((A * w[:, None]).T @ A)
    return heard, e, w, la, lb, theta, cov
