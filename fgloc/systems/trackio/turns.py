"""Turn detection (TrackIO §3.1.2) by a robust likelihood-ratio test on a node's ranges.

A walker's constant-velocity model is wrong across a turn. Over the last `window_s` of a
node's ranges (to the UAV, beacons, other nodes: each with the other end's predicted
position and a sigma that includes that end's uncertainty), two models are fitted by robust
(Huber) Gauss-Newton: one constant horizontal velocity (H0), and a velocity that changes at
a break time tau inside the window, the path continuous at tau (H1). The largest drop of the
robust cost from H0 to H1 over the grid of breaks is tested against chi-square with 2 degrees
of freedom (the velocity change) at the false-alarm probability `p_false` shared among the
grid's breaks (Bonferroni), after dividing by the node's variance factor for correlated range
errors (NLOS excess persists: many ranges are worth few).

The test is calibrated for the noise it meets, not for the declared sigmas (`calibrate`):
indoor range errors are a mixture (positive NLOS excess on a share of ranges, a multipath
tail, gross outliers, a sigma that is wrong), and scored at the declared sigma such residuals
make a velocity change of every few seconds. So the window's residual scale is estimated from
the H0 fit's normalised residuals by their median absolute deviation (never below the
declared), both models are fitted at it, and the drop is divided by the Huber kernel's
dispersion E[psi^2] / E[psi'] of those residuals: the drop of a robust cost between nested
fits is that times chi-square for any error distribution (Schrader and Hettmansperger's
robust likelihood-ratio test). Nothing here is fitted to one simulator: the level is a
probability, the scale and dispersion are the window's own. So is the correlation of the
errors in time (`window_variance_factor`: the lag-one correlation of consecutive residuals
of each link in the best break's fit; a persisting NLOS excess makes many ranges worth few),
which replaces the caller's variance factor: one from the innovations counts the state's own
slowly varying error as correlated range error, and halved the test's power on white noise.

A detected break cuts the node's aperture there: ranges before it are dropped from the
test's window, so the same turn is not found twice and the next test sees only the new leg.
The paper fits Gaussian mixtures to the residuals of one fit; testing a second model against
the first asks the same question (is the velocity uniform?) with a known false-alarm rate.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from factors import huber_weights
from fgloc.core.timebase import TIME_EPS_S, elapsed_exceeds, elapsed_reaches

HUBER_K = 2.0  # robust kernel on normalised residuals: NLOS and outliers do not make turns
ITERATIONS = 6
MAD_TO_SIGMA = 1.4826  # a Gaussian's sigma per median absolute deviation
MAX_RHO = 0.9  # a window's errors are never taken as more than 19 times as correlated


@dataclass(frozen=True)
class TurnTestConfig:
    window_s: float = 5.0  # ranges a test looks back over
    test_every_s: float = 0.5  # how often a node is tested
    p_false: float = 1e-3  # false-alarm probability of one test
    break_step_s: float = 0.25  # grid of break times
    min_leg_s: float = 0.75  # data on each side of a break
    min_ranges: int = 12
    calibrate: bool = True  # scale, dispersion and correlation of the residuals from the window
    coherent: bool = True  # the evidence must hold without its strongest link (calibrate only)
    p_coherent: float = 1e-3  # the level the rest is tested at (5 %: more recall, more alarms)


@dataclass(frozen=True)
class Turn:
    """A detected velocity change: when it was found (`t_s`), the break (`break_t_s`), the
    likelihood-ratio statistic and its threshold, and the velocities either side (m/s)."""

    node_id: str
    t_s: float
    break_t_s: float
    statistic: float
    threshold: float
    world_v_before: np.ndarray
    world_v_after: np.ndarray


@dataclass
class _Window:
    t: deque[float] = field(default_factory=deque)
    other: deque[np.ndarray] = field(default_factory=deque)
    range_m: deque[float] = field(default_factory=deque)
    sigma_m: deque[float] = field(default_factory=deque)
    link: deque[str] = field(default_factory=deque)
    last_test_t: float = -np.inf


class TurnDetector:
    """Per-node windows of ranges and the likelihood-ratio test of a velocity change."""

    def __init__(self, config: TurnTestConfig | None = None) -> None:
        self.config = config or TurnTestConfig()
        self._windows: dict[str, _Window] = {}

    def add(
        self,
        node_id: str,
        t_s: float,
        world_p_other: np.ndarray,
        range_m: float,
        sigma_m: float,
        link: str = "",
    ) -> None:
        """One range of `node_id` to a point predicted at `world_p_other`, with its sigma
        (`link`: the other end's id, whose consecutive ranges' correlation is measured)."""
        w = self._windows.setdefault(node_id, _Window())
        w.t.append(t_s)
        w.other.append(np.asarray(world_p_other, dtype=float))
        w.range_m.append(range_m)
        w.sigma_m.append(sigma_m)
        w.link.append(link)
        while w.t and elapsed_exceeds(w.t[0], t_s, self.config.window_s):
            for q in (w.t, w.other, w.range_m, w.sigma_m, w.link):
                q.popleft()

    def forget(self, node_id: str) -> None:
        self._windows.pop(node_id, None)

    def due(self, node_id: str, now_s: float) -> bool:
        w = self._windows.get(node_id)
        return w is not None and elapsed_reaches(w.last_test_t, now_s, self.config.test_every_s)

    def test(
        self,
        node_id: str,
        now_s: float,
        world_p_now: np.ndarray,
        world_v_now: np.ndarray,
        variance_factor: float = 1.0,
    ) -> Turn | None:
        """Test the node's window at `now_s`, starting the fits from its predicted position
        and velocity; a detected turn cuts the window at its break."""
        w = self._windows.get(node_id)
        cfg = self.config
        if w is None:
            return None
        w.last_test_t = now_s
        if len(w.t) < cfg.min_ranges:
            return None
        dt = np.array(w.t) - now_s  # times relative to the test's: the same on any clock
        # a window with a hole (the node unheard for longer than a leg: its state across it
        # is a coast, not a track) or not yet full (after entry) is no test
        full = dt[-1] - dt[0] >= cfg.window_s - cfg.test_every_s - TIME_EPS_S
        if not full or float(np.max(np.diff(dt), initial=0.0)) > cfg.min_leg_s:
            return None
        breaks = _break_grid(dt, cfg)
        if not len(breaks):
            return None
        rows = _Rows(dt, np.array(w.other), np.array(w.range_m), np.array(w.sigma_m))
        z = float(world_p_now[2])
        start0 = np.array([world_p_now[0], world_p_now[1], world_v_now[0], world_v_now[1]])
        legs0 = _legs_uniform(rows.dt)
        theta0, cost0 = _fit(rows, legs0, start0.reshape(1, 2, 2), z)
        if cfg.calibrate:
            # the residuals' own scale, not the declared one: NLOS, multipath and a wrong
            # sigma widen it; both models are fitted and scored at it
            x0 = _unit_and_residual(rows, legs0, theta0, z)[1][0] / rows.sigma_m
            scale = robust_scale(x0)
            if scale > 1.0:
                rows = replace(rows, sigma_m=rows.sigma_m * scale)
                theta0, cost0 = _fit(rows, legs0, theta0, z)
        # every break at once; each started from the H0 path in its parameters: the
        # position at the break, the same velocity both sides
        p0, v0 = theta0[0, 0], theta0[0, 1]
        p_tau = p0[None, :] + breaks[:, None] * v0[None, :]
        v = np.broadcast_to(v0, p_tau.shape)
        legs1 = _legs_break(rows.dt, breaks)
        theta1, cost1 = _fit(rows, legs1, np.stack([p_tau, v, v], 1), z)
        k = int(np.argmin(cost1))
        best = (float(cost1[k]), float(breaks[k]), theta1[k])
        cost0_h0 = float(cost0[0])
        dispersion = max(variance_factor, 1.0)
        drop = cost0_h0 - best[0]
        threshold = _threshold(cfg.p_false, len(breaks))
        if cfg.calibrate:
            # what the residuals of the best break's fit (white under either hypothesis when
            # it holds) say of their tails and of their correlation in time, per link
            x1 = _unit_and_residual(rows, legs1[k : k + 1], theta1[k : k + 1], z)[1][0]
            x1 /= rows.sigma_m
            link = np.array(w.link)
            dispersion = huber_dispersion(x1) * window_variance_factor(x1, link)
            if cfg.coherent and drop / dispersion > threshold:
                # a velocity change moves the ranges of every link; an error of one link (its
                # NLOS, the other end's own drifting estimate) moves one: the evidence must
                # hold without the link that gives the most of it: the rest is significant at
                # the break found (`p_coherent`, one test: the grid's multiplicity was spent
                # finding the break)
                x0 = _unit_and_residual(rows, legs0, theta0, z)[1][0] / rows.sigma_m
                rest = drop - most_of_one_link(_huber_cost(x0) - _huber_cost(x1), link)
                if rest / dispersion <= _threshold(cfg.p_coherent, 1):
                    return None
        statistic = drop / dispersion
        if statistic <= threshold:
            return None
        tau, theta1 = best[1], best[2]
        self._cut(w, now_s + tau)
        return Turn(
            node_id,
            now_s,
            now_s + tau,
            float(statistic),
            threshold,
            np.array([*theta1[1], 0.0]),
            np.array([*theta1[2], 0.0]),
        )

    @staticmethod
    def _cut(w: _Window, break_t_s: float) -> None:
        while w.t and elapsed_exceeds(w.t[0], break_t_s, 0.0):
            for q in (w.t, w.other, w.range_m, w.sigma_m, w.link):
                q.popleft()


@dataclass(frozen=True)
class _Rows:
    dt: np.ndarray  # sample time relative to the test's time (s)
    other: np.ndarray  # (n, 3) other ends (m)
    range_m: np.ndarray
    sigma_m: np.ndarray


@lru_cache(maxsize=256)
def _threshold(p_false: float, n_breaks: int) -> float:
    """The chi-square (2 dof) level of one test over `n_breaks` breaks (Bonferroni)."""
    return float(chi2.isf(p_false / n_breaks, df=2))


def robust_scale(x: np.ndarray) -> float:
    """The scale of normalised residuals `x` by their median absolute deviation (1 for
    Gaussian residuals of the declared sigma), never below 1: a window is never trusted
    more than its sigmas say."""
    if len(x) < 2:
        return 1.0
    mad = float(np.median(np.abs(x - np.median(x))))
    return max(MAD_TO_SIGMA * mad, 1.0)


def most_of_one_link(drop: np.ndarray, link: np.ndarray) -> float:
    """The largest share of a drop of cost (`drop`: each range's) that one link gives (0
    when the window has one link: then there is nothing to check it against)."""
    names = np.unique(link)
    if len(names) < 2:
        return 0.0
    return max(0.0, max(float(drop[link == name].sum()) for name in names))


def window_variance_factor(x: np.ndarray, link: np.ndarray) -> float:
    """(1 + rho) / (1 - rho) for the lag-one correlation rho of the (clipped, per link
    centred) residuals `x` of consecutive ranges of one link (`link`: each range's), pooled
    over the window's links: persisting NLOS makes many ranges worth few (1 when white)."""
    num = den = 0.0
    pairs = 0
    for name in np.unique(link):
        z = np.clip(x[link == name], -HUBER_K, HUBER_K)
        if len(z) < 3:
            continue
        z = z - z.mean()
        num += float(z[1:] @ z[:-1])
        den += float(z @ z)
        pairs += len(z) - 1
    if den <= 0.0:
        return 1.0
    # a few dozen pairs estimate rho low by about (1 + 3 rho) / n (Kendall): corrected
    rho = num / den
    rho += (1.0 + 3.0 * rho) / max(pairs, 1)
    rho = min(max(rho, 0.0), MAX_RHO)
    return (1.0 + rho) / (1.0 - rho)


def huber_dispersion(x: np.ndarray) -> float:
    """E[psi^2] / E[psi'] of the Huber kernel on normalised residuals `x`: the drop of the
    robust cost between two nested fits is this times chi-square (Schrader and
    Hettmansperger's robust likelihood-ratio test), for any error distribution; about 0.92
    for Gaussian residuals at k = 2, larger for heavy tails (never below 1 here, so the test
    is never bolder than the Gaussian one)."""
    if not len(x):
        return 1.0
    psi = np.clip(x, -HUBER_K, HUBER_K)
    inside = float(np.mean(np.abs(x) <= HUBER_K))
    return max(float(np.mean(psi * psi)) / max(inside, 1.0 / len(x)), 1.0)


def _break_grid(dt: np.ndarray, cfg: TurnTestConfig) -> np.ndarray:
    """Break times (relative, s) `min_leg_s` inside the window's ends, `break_step_s` apart."""
    lo, hi = dt[0] + cfg.min_leg_s, dt[-1] - cfg.min_leg_s
    n = int(np.floor((hi - lo) / cfg.break_step_s + TIME_EPS_S / cfg.break_step_s))
    if hi < lo - TIME_EPS_S:
        return np.zeros(0)
    return lo + cfg.break_step_s * np.arange(max(n, 0) + 1)


def _legs_uniform(dt: np.ndarray) -> np.ndarray:
    """(1, n, 2): horizontal position = p + dt v, the position at the test's time."""
    return np.stack([np.ones_like(dt), dt], axis=1)[None]


def _legs_break(dt: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """(m, n, 3) for m breaks: position = p + before v1 + after v2, p at the break."""
    rel = dt[None, :] - taus[:, None]
    before, after = np.where(rel < 0.0, rel, 0.0), np.where(rel >= 0.0, rel, 0.0)
    return np.stack([np.ones_like(rel), before, after], axis=2)


def _fit(
    rows: _Rows, legs: np.ndarray, theta: np.ndarray, z: float
) -> tuple[np.ndarray, np.ndarray]:
    """Robust Gauss-Newton on the ranges for a batch of m models: the horizontal position of
    row n is `sum_l legs[m, n, l] * theta[m, l]` (`theta` (m, L, 2): a position and
    velocities); returns the parameters and each fit's cost, twice the Huber loss of the
    normalised residuals (the chi-square where residuals are small)."""
    theta = np.array(theta, dtype=float)
    m, n, n_legs = legs.shape
    damping = 1e-9 * np.eye(2 * n_legs)
    for _ in range(ITERATIONS):
        u, r = _unit_and_residual(rows, legs, theta, z)
        x = r / rows.sigma_m
        w = huber_weights(x, HUBER_K)
        jac = (legs[..., :, None] * u[..., None, :2]).reshape(m, n, 2 * n_legs)
        jac /= rows.sigma_m[:, None]
        jw_t = np.swapaxes(jac * w[..., None], 1, 2)
        normal = jw_t @ jac + damping
        gradient = (jw_t @ x[..., None])[..., 0]
        step = -np.linalg.solve(normal, gradient[..., None])[..., 0]
        theta = theta + step.reshape(m, n_legs, 2)
        if float(np.abs(step).max()) < 1e-4:
            break
    _, r = _unit_and_residual(rows, legs, theta, z)
    return theta, np.sum(_huber_cost(r / rows.sigma_m), axis=1)


def _unit_and_residual(
    rows: _Rows, legs: np.ndarray, theta: np.ndarray, z: float
) -> tuple[np.ndarray, np.ndarray]:
    xy = legs @ theta  # (m, n, 2)
    diff = np.concatenate([xy, np.full(xy.shape[:2] + (1,), z)], axis=2) - rows.other
    dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-6)
    return diff / dist[..., None], dist - rows.range_m


def _huber_cost(x: np.ndarray) -> np.ndarray:
    a = np.abs(x)
    return np.where(a <= HUBER_K, a * a, 2.0 * HUBER_K * a - HUBER_K * HUBER_K)
