"""How fast a node's fix bias wanders, estimated from its fixes (fgloc issue 24: prefer
estimating a quantity to fixing it).

A fix minus the node's predicted position (its innovation) is the receiver's bias plus white
noise plus the prediction's own error. For a bias that random-walks at q m/√s, the mean
square difference of two innovations `lag` seconds apart, per axis, is the variogram

    d2(lag) = a + q^2 lag,

where the nugget a is twice the white noise and the prediction's error; a Gauss–Markov bias
of sigma s and time constant tau looks the same over lags well below tau, at
q^2 = 2 s^2 / tau. So q^2 is the slope of d2 against the lag, fitted by least squares over
the node's recent innovations (`fix.bias_walk_window_s`) at lags in `fix.bias_walk_lags_s`,
and shrunk towards the configured `fix.bias_walk_m_sqrt_s` (in log space) as if the prior
were `fix.bias_walk_prior_s` seconds of data. The fitted walk links the node's next bias
states (`fgloc.estimator.biases`). The configured walk is its floor (`fix.bias_walk_tighten`
lets it go lower): a walk too tight makes the node confidently wrong, one too loose costs a
little of the fixes' information, and measured, fitting below the configured walk lost on
held-out seeds where the bias really was that tight (docs/results.md).

Why: the configured walk is right for one receiver only. On fgloc's simulated testbed the
bias moves at 0.1 m/√s on the `clean` profile and about 0.9 m/√s on `typical+gps-gm`; a walk
too tight pulls the UAV, and every node ranged from it, towards the fixes' bias, a walk too
loose throws the fixes away (docs/results.md, "The fix bias's walk, estimated").
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import FixConfig
from fgloc.core.timebase import TIME_EPS_S, elapsed_exceeds, elapsed_reaches

MIN_RATE, MAX_RATE = 0.02, 5.0  # m/√s: the fitted walk is kept within these
# fixes closer than this after the last kept one are not kept: a fit costs the same at any
# fix rate (at most window / SPACING_S samples), and times that do not advance add nothing
SPACING_S = 0.1


@dataclass
class _Node:
    samples: deque[tuple[float, np.ndarray]] = field(default_factory=deque)
    fitted_t: float = -math.inf  # when the rate was last fitted
    rate: float | None = None  # ... and to what (None: not yet)


class BiasWalk:
    """Each node's fitted bias walk (m/√s), from its accepted fix innovations."""

    def __init__(self, config: FixConfig) -> None:
        self.config = config
        self._nodes: dict[str, _Node] = {}

    def observe(self, node_id: str, t: float, innovation: np.ndarray) -> None:
        """One accepted fix's innovation (fix minus predicted position, xyz); not kept if it
        is not finite or comes within `SPACING_S` of the last kept one (or before it)."""
        v = np.asarray(innovation, float)[:3]
        node = self._nodes.setdefault(node_id, _Node())
        if not np.isfinite(v).all() or not math.isfinite(t):
            return
        if node.samples and not elapsed_reaches(node.samples[-1][0], t, SPACING_S):
            return
        node.samples.append((t, v.copy()))
        window = self.config.bias_walk_window_s
        while node.samples and elapsed_exceeds(node.samples[0][0], t, window):
            node.samples.popleft()

    def rate(self, node_id: str, t: float) -> float:
        """The node's walk at `t`: refitted at most once a second of the log."""
        cfg = self.config
        node = self._nodes.get(node_id)
        if node is None or not cfg.bias_walk_estimate:
            return cfg.bias_walk_m_sqrt_s
        if node.rate is None or elapsed_reaches(node.fitted_t, t, 1.0):
            node.rate, node.fitted_t = self._fit(node), t
        return node.rate

    def _fit(self, node: _Node) -> float:
        cfg = self.config
        q0 = cfg.bias_walk_m_sqrt_s
        if len(node.samples) < 3:
            return q0
        t = np.array([s[0] for s in node.samples])
        v = np.array([s[1] for s in node.samples])
        slope, span = variogram_slope(t, v, *cfg.bias_walk_lags_s)
        if slope is None or not math.isfinite(slope):
            return q0
        # shrunk in log space: a walk of a tenth of the prior's is as far from it as ten times
        q = math.sqrt(max(slope, MIN_RATE**2))
        k = cfg.bias_walk_prior_s
        log_q = (span * math.log(q) + k * math.log(q0)) / (span + k)
        least = MIN_RATE if cfg.bias_walk_tighten else q0
        return float(np.clip(math.exp(log_q), least, MAX_RATE))

    def forget(self, node_id: str) -> None:
        """The node's chain was dropped: its innovations are of an estimate that is gone."""
        self._nodes.pop(node_id, None)


def variogram_slope(
    t: np.ndarray, v: np.ndarray, min_lag_s: float, max_lag_s: float
) -> tuple[float | None, float]:
    """The least-squares slope (m²/s) of the per-axis mean square difference of `v`'s rows
    against their time difference, over pairs `min_lag_s`..`max_lag_s` apart, and the time
    span (s) of the samples (`t` in order); (None, 0) with too few pairs or lags."""
    n = len(t)
    lags: list[np.ndarray] = []
    d2: list[np.ndarray] = []
    for k in range(1, n):
        dt = t[k:] - t[:-k]
        if float(dt.min()) > max_lag_s + TIME_EPS_S:
            break
        # a lag on the band's edge, up to clock rounding, is in it (`fgloc.core.timebase`)
        keep = (dt >= min_lag_s - TIME_EPS_S) & (dt <= max_lag_s + TIME_EPS_S)
        if keep.any():
            lags.append(dt[keep])
            d2.append(np.mean((v[k:] - v[:-k])[keep] ** 2, axis=1))
    if not lags:
        return None, 0.0
    x, y = np.concatenate(lags), np.concatenate(d2)
    if x.size < 3 or float(np.ptp(x)) < 0.25 * (max_lag_s - min_lag_s):
        return None, 0.0
    xc = x - x.mean()
    slope = float(xc @ (y - y.mean()) / (xc @ xc))
    return slope, float(t[-1] - t[0])
