"""The fix bias's walk fitted to a node's fixes (`fgloc.estimator.biaswalk`): it finds the
walk a receiver's bias really has, from a tenth to three times the configured one (which is
its floor by default), reads a Gauss-Markov bias as the walk it is over short lags, does not
depend on the clock's origin, and the bias states from then on are linked by it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgloc.core.config import FixConfig, load_config
from fgloc.core.errors import ConfigError
from fgloc.core.keys import KeyAllocator
from fgloc.estimator.biases import FixBiases
from fgloc.estimator.biaswalk import BiasWalk, variogram_slope
from fgloc.estimator.delta import GraphDelta
from tests.helpers import gauss_markov_fixes

DT = 0.2  # 5 Hz fixes


def _walk(seed: int, n: int, q: float, white: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    bias = np.cumsum(rng.normal(0.0, q * np.sqrt(DT), (n, 3)), axis=0) + rng.normal(0, 2, 3)
    return bias + rng.normal(0.0, white, (n, 3))


def _gauss_markov(seed: int, n: int, sigma: float, tau: float) -> np.ndarray:
    return gauss_markov_fixes(np.random.default_rng(seed), n, DT, sigma, tau, 0.3)


def _fitted(innovations: np.ndarray, t0: float = 0.0, config: FixConfig | None = None) -> float:
    walk = BiasWalk(config or FixConfig())
    for k, v in enumerate(innovations):
        walk.observe("uav", t0 + k * DT, v)
    return walk.rate("uav", t0 + len(innovations) * DT)


FREE = FixConfig(bias_walk_tighten=True)  # the fit free to go below the configured walk


@pytest.mark.parametrize("q", [0.03, 0.1, 0.3, 1.0])
def test_the_fitted_walk_is_the_receivers_within_its_spread(q: float) -> None:
    rates = np.array([_fitted(_walk(seed, 600, q), config=FREE) for seed in range(12)])
    # the last 60 s of two minutes of fixes; the prior (0.3) is worth 10 s, in log space
    prior_pull = (0.3 / q) ** (10.0 / 70.0)
    assert np.median(rates) == pytest.approx(q * prior_pull, rel=0.25)
    assert np.all((rates > 0.5 * q) & (rates < 2.0 * q * prior_pull))


def test_by_default_the_configured_walk_is_the_least() -> None:
    assert _fitted(_walk(2, 600, 0.05)) == 0.3  # a walk that tight: the configured 0.3
    assert _fitted(_walk(2, 600, 1.0)) > 0.6  # looser: fitted


def test_a_gauss_markov_bias_reads_as_its_short_lag_walk() -> None:
    sigma, tau = 2.8, 20.0  # typical+gps-gm's horizontal bias
    rates = np.array([_fitted(_gauss_markov(seed, 600, sigma, tau)) for seed in range(12)])
    short_lag = np.sqrt(2.0 * sigma**2 / tau)  # 0.89 m/√s
    # the variogram bends over 1..10 s (a tenth to a half of tau): below, not far below
    assert 0.55 * short_lag < np.median(rates) < 1.0 * short_lag


def test_before_any_fix_and_with_the_estimate_off_it_is_the_configured_walk() -> None:
    walk = BiasWalk(FixConfig())
    assert walk.rate("uav", 0.0) == 0.3
    innovations = _walk(1, 600, 1.0)
    off = FixConfig(bias_walk_estimate=False)
    assert _fitted(innovations, config=off) == 0.3
    assert _fitted(innovations[:3]) == 0.3  # three fixes: no lag band to fit over


def test_the_fit_does_not_depend_on_the_clocks_origin() -> None:
    innovations = _walk(3, 600, 0.5)
    at_zero = _fitted(innovations)
    assert at_zero > 0.3  # fitted, not the configured floor
    for t0 in (0.05, 1000.0, 1.7e9):
        assert _fitted(innovations, t0=t0) == pytest.approx(at_zero, rel=1e-6)


def test_the_window_bounds_what_is_kept_and_follows_a_change() -> None:
    slow, fast = _walk(4, 600, 0.1), _walk(5, 600, 1.0)
    walk = BiasWalk(FREE)
    for k, v in enumerate(np.vstack([slow, fast + slow[-1] - fast[0]])):
        walk.observe("uav", k * DT, v)
        if k == 599:
            assert walk.rate("uav", k * DT) < 0.2
    assert len(walk._nodes["uav"].samples) <= 60.0 / DT + 1
    assert walk.rate("uav", 1200 * DT) > 0.6  # the last 60 s are all of the fast walk


def test_variogram_slope_is_exact_on_a_deterministic_walk() -> None:
    # |v(t + l) - v(t)|^2 = l^2 for v linear in t: a slope of 2 l over the lags, mean 2 * 5.5
    t = np.arange(0.0, 30.0, 0.5)
    v = np.outer(t, np.ones(3))
    slope, span = variogram_slope(t, v, 1.0, 10.0)
    lags = np.concatenate([np.full(len(t) - k, 0.5 * k) for k in range(2, 21)])
    expected = np.polyfit(lags, lags**2, 1)[0]
    assert slope == pytest.approx(expected) and span == pytest.approx(29.5)
    assert variogram_slope(t[:2], v[:2], 1.0, 10.0) == (None, 0.0)


def test_the_next_bias_step_is_linked_by_the_fitted_walk() -> None:
    biases = FixBiases(FixConfig(), KeyAllocator())
    delta = GraphDelta()
    sigma = np.full(3, 2.5)
    biases.key("uav", 0.0, sigma, delta)
    biases.walk_m_sqrt_s["uav"] = 0.9
    biases.key("uav", 4.0, sigma, delta)
    step = delta.factors.at(delta.factors.size() - 1)
    assert isinstance(step, gtsam.BetweenFactorPoint3)
    whitened = step.noiseModel().whiten(np.ones(3))
    assert whitened == pytest.approx(np.ones(3) / (0.9 * np.sqrt(4.0)))


def test_lags_outside_the_window_are_a_config_error() -> None:
    with pytest.raises(ConfigError, match="bias_walk_lags_s"):
        load_config(fix={"bias_walk_lags_s": [5.0, 2.0]})
    with pytest.raises(ConfigError, match="bias_walk_lags_s"):
        load_config(fix={"bias_walk_window_s": 8.0})


def test_bad_innovations_are_not_kept_and_a_fit_costs_the_same_at_any_rate() -> None:
    innovations = _walk(6, 600, 0.8)
    clean = _fitted(innovations)
    spoilt = innovations.copy()
    spoilt[100] = np.nan
    spoilt[200, 1] = np.inf
    walk = BiasWalk(FixConfig())
    for k, v in enumerate(spoilt):
        walk.observe("uav", k * DT, v)
    assert np.isfinite(walk.rate("uav", 600 * DT)) and walk.rate("uav", 600 * DT) > 0.3
    # 1 kHz fixes, and fixes whose time does not advance: the window keeps one per 0.1 s
    fast = BiasWalk(FixConfig())
    for k in range(120_000):
        fast.observe("uav", k * 1e-3, innovations[k // 200])
        fast.observe("uav", k * 1e-3, innovations[0])  # the same time again: not kept
    assert len(fast._nodes["uav"].samples) <= 60.0 / 0.1 + 1
    assert clean > 0.3
