"""The NLOS mixture likelihood (fgloc.estimator.nlos): its densities, its posteriors, and that
its streaming EM recovers the share and the mean excess it is fed, per link too."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate

from fgloc.core.config import NlosConfig
from fgloc.estimator.nlos import NlosMixture, log_nlos, nlos_excess_mean, posteriors

pytestmark = pytest.mark.unit


@pytest.mark.parametrize(("s", "mu"), [(0.1, 0.5), (0.3, 0.2), (0.05, 1.5)])
def test_nlos_density_is_the_convolution_of_an_exponential_and_a_normal(s: float, mu: float):
    total, _ = integrate.quad(
        lambda r: np.exp(log_nlos(np.array(r), np.array(s), mu)), -2, 40, limit=200
    )
    assert total == pytest.approx(1.0, abs=1e-6)
    for r in (-0.2, 0.0, 0.3, 1.0):
        conv, _ = integrate.quad(
            lambda e, r=r: (
                np.exp(-e / mu) / mu * np.exp(-0.5 * ((r - e) / s) ** 2) / (s * np.sqrt(2 * np.pi))
            ),
            0,
            np.inf,
        )
        assert float(np.exp(log_nlos(np.array(r), np.array(s), mu))) == pytest.approx(
            conv, rel=1e-6
        )


@pytest.mark.parametrize("r", [-0.1, 0.2, 0.8])
def test_excess_given_the_residual_is_the_posterior_mean(r: float):
    s, mu = 0.15, 0.5

    def joint(e: float) -> float:
        return np.exp(-e / mu - 0.5 * ((r - e) / s) ** 2)

    num, _ = integrate.quad(lambda e: e * joint(e), 0, np.inf)
    den, _ = integrate.quad(joint, 0, np.inf)
    assert float(nlos_excess_mean(np.array(r), np.array(s), mu)) == pytest.approx(
        num / den, rel=1e-6
    )


def test_posteriors_favour_line_of_sight_near_zero_and_nlos_far_long():
    r = np.array([-0.3, 0.0, 0.05, 1.0, 3.0])
    los, nlos = posteriors(r, np.full(5, 0.1), np.full(5, 0.3), 0.5, 0.01, 20.0)
    assert np.all(los + nlos <= 1.0 + 1e-12)
    assert los[1] > 0.9 and los[2] > 0.8
    assert los[3] < 0.01 and nlos[3] > 0.95
    assert nlos[0] < 0.05 < los[0]  # NLOS never shortens a range
    assert los[4] < 1e-6


def test_streaming_em_recovers_share_and_mean_excess():
    rng = np.random.default_rng(4)
    mix = NlosMixture(NlosConfig(enabled=True, prior_weight=20.0, forget_s=1e9))
    n, sigma = 6000, 0.1
    nlos = rng.random(n) < 0.4
    r = rng.normal(0.0, sigma, n) + np.where(nlos, rng.exponential(0.6, n), 0.0)
    links = [(f"n{i % 30}", "uav") for i in range(n)]
    for i in range(n):
        mix.observe(*links[i], t=i * 0.01, r=float(r[i]), s=sigma)
    assert mix.share == pytest.approx(0.4, abs=0.03)
    assert mix.mean_excess_m == pytest.approx(0.6, rel=0.1)


def _fed_in_rounds(mix: NlosMixture, r: np.ndarray, sigma: float, per_round: int) -> None:
    """`r` observed `per_round` at a time at 6 Hz, each round refitted, as online."""
    for k in range(0, len(r), per_round):
        for i in range(k, min(k + per_round, len(r))):
            mix.observe(f"n{i % 30}", "uav", (k // per_round) / 6.0, float(r[i]), sigma)
        mix.refit()


def test_the_refit_finds_no_nlos_in_gaussian_residuals():
    """60 s of 100 line-of-sight ranges a second, from the prior share 0.2."""
    rng = np.random.default_rng(7)
    mix = NlosMixture(NlosConfig(enabled=True))
    _fed_in_rounds(mix, rng.normal(0.0, 0.1, 6000), 0.1, 17)
    assert mix.share < 0.03


def test_the_refit_follows_nlos_that_starts_mid_run():
    """30 s clear, then 30 s with 40 % NLOS of mean 0.6 m: the refitted share and mean excess
    are the new data's within a forgetting time."""
    rng = np.random.default_rng(8)
    n = 3000
    nlos = rng.random(n) < 0.4
    late = rng.normal(0.0, 0.1, n) + np.where(nlos, rng.exponential(0.6, n), 0.0)
    mix = NlosMixture(NlosConfig(enabled=True, forget_s=10.0))
    _fed_in_rounds(mix, np.concatenate([rng.normal(0.0, 0.1, n), late]), 0.1, 17)
    assert mix.share == pytest.approx(0.4, abs=0.06)
    assert mix.mean_excess_m == pytest.approx(0.6, rel=0.2)


def test_a_link_in_an_nlos_episode_is_suspected_and_an_iid_link_is_not():
    rng = np.random.default_rng(5)
    mix = NlosMixture(NlosConfig(enabled=True))
    sigma = 0.1
    for i in range(600):
        t = i * 0.05
        mix.observe("a", "uav", t, float(rng.normal(0.0, sigma)), sigma)  # clear
        mix.observe("b", "uav", t, float(rng.normal(0.8, sigma)), sigma)  # behind a wall
        excess = rng.exponential(0.5) if rng.random() < 0.2 else 0.0
        mix.observe("c", "uav", t, float(rng.normal(excess, sigma)), sigma)  # iid 20 %
    t_end = 600 * 0.05
    g = mix.share
    assert mix.link_share("b", "uav", t_end) > 0.8
    assert mix.link_share("a", "uav", t_end) < 0.5 * g
    assert abs(mix.link_share("c", "uav", t_end) - 0.2) < 0.15
    # a residual of 0.15 m (1.5 sigma long) is trusted on the clear link, not the walled one
    w_a = mix.weight("a", "uav", t_end, 0.15, sigma)
    w_b = mix.weight("b", "uav", t_end, 0.15, sigma)
    assert w_a > 0.7 and w_b < 0.3


@pytest.mark.accuracy  # one 40 s run: 25-30 s
def test_online_with_the_mixture_tracks_through_iid_nlos() -> None:
    """typical+nlos-iid seed 4, 10-40 s: with the Huber kernel hop1 static/walking medians
    0.59 / 0.80 m, with the mixture 0.37 / 0.63 m (measured at 49f5cbe); every range in the
    window is weighed again at the estimate."""
    from fgloc.core.config import load_config
    from fgloc.eval.metrics import evaluate
    from fgloc.io.logformat import ReadReport
    from fgloc.pipeline.loop import run_online
    from tests.helpers import simulated_testbed

    sim = simulated_testbed(seed=4, duration_s=40.0, radio="typical+nlos-iid")
    config = load_config(nlos={"enabled": True})
    summary = run_online(sim.records, config, ReadReport(), keep_estimates=True)
    res = evaluate(summary.estimates, sim.truth, (10.0, 40.0)).by_group()
    assert res["hop1-static"].h_median < 0.5
    assert res["hop1-walking"].h_median < 0.8
    assert summary.counts["re-weighed: range (NLOS mixture)"] > 1000


def test_a_node_s_wider_residuals_are_fitted_as_its_scale_not_taken_for_nlos():
    rng = np.random.default_rng(7)
    cfg = NlosConfig(enabled=True, node_scale=True)
    n, sigma = 600, 0.1
    # each node ranges anchors of its own: an end's scale is fitted over all its ranges, an
    # anchor's too, so a shared anchor would carry the walker's scale to the still node
    links = [("walker", f"b{i % 4}") if i % 2 else ("still", f"a{i % 4}") for i in range(n)]
    wide = np.array([a == "walker" for a, _ in links])
    r = rng.normal(0.0, np.where(wide, 3.0 * sigma, sigma))
    fitted = NlosMixture(cfg).weights(links, np.zeros(n), r, np.full(n, sigma))
    bare = NlosMixture(NlosConfig(enabled=True)).weights(links, np.zeros(n), r, np.full(n, sigma))
    # the walker's long line-of-sight ranges (2-6 sigma) are taken for NLOS at the declared
    # sigma, not at its fitted scale...
    long = wide & (r > 2.0 * sigma) & (r < 6.0 * sigma)
    assert np.median(bare[long]) < 0.3 < 0.7 < np.median(fitted[long])
    # ...and the still node's narrow residuals are weighed as before
    assert np.median(np.abs(fitted[~wide] - bare[~wide])) < 0.02
