"""A link's persistent NLOS excess, estimated beside the mixture (fgloc.estimator.linkexcess):
recovered where it persists, near zero where there is none, and not taken for independent
NLOS's mean."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.config import NlosConfig
from fgloc.estimator.linkexcess import LinkExcess

SIGMA = 0.1
LINKS = [("uav", f"n{i}") for i in range(4)]


def _window(rng: np.random.Generator, excess: np.ndarray) -> tuple[list[tuple[str, str]], ...]:
    """Four links ranged at 5 Hz for 40 s; `excess(link, t)` added to each range."""
    t = np.arange(0.0, 40.0, 0.2)
    links = [link for link in LINKS for _ in t]
    times = np.tile(t, len(LINKS))
    r = excess + rng.normal(0.0, SIGMA, len(times))
    return links, times, r  # type: ignore[return-value]


def _weigh(model: LinkExcess, links, times, r, share=0.2, spread=0.0, rounds=8):  # type: ignore[no-untyped-def]
    """`rounds` rounds on the same window (the EM's steps), the last one's answer."""
    n = len(r)
    for _ in range(rounds):
        w, off, sig = model.weigh(
            links,
            times,
            r,
            np.full(n, SIGMA),
            np.full(n, spread),
            np.full(n, share),
            0.5,
            0.01,
            20.0,
        )
    return w, off, sig


def test_a_persisting_excess_is_recovered_and_its_ranges_kept() -> None:
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 40.0, 0.2)
    episode = np.where((t >= 10.0) & (t < 30.0), 0.6, 0.0)
    excess = np.concatenate([episode, np.zeros(len(t) * 3)])
    links, times, r = _window(rng, excess)
    model = LinkExcess(NlosConfig())
    w, off, sig = _weigh(model, links, times, r)
    inside = (np.asarray(links)[:, 1] == "n0") & (times >= 12.0) & (times < 28.0)
    assert np.median(off[inside]) == pytest.approx(0.6, abs=0.05)
    assert np.median(w[inside]) > 0.9  # the ranges inform the position again
    assert np.median(off[~inside & (excess == 0.0)]) < 0.02
    assert np.all(sig >= SIGMA)


def test_gaussian_noise_leaves_the_offsets_near_zero() -> None:
    rng = np.random.default_rng(6)
    links, times, r = _window(rng, np.zeros(len(LINKS) * 200))
    model = LinkExcess(NlosConfig())
    w, off, _ = _weigh(model, links, times, r)
    assert np.percentile(off, 90) < 0.03
    assert np.median(w) > 0.9  # what the independent share of 0.2 leaves


def test_independent_nlos_is_not_taken_for_a_persisting_excess() -> None:
    """Excess drawn per range on 40 % of them: the line-of-sight ranges keep no offset (the
    link's mean excess is not subtracted from them), the far NLOS ones lose their weight."""
    rng = np.random.default_rng(7)
    n = len(LINKS) * 200
    nlos = rng.random(n) < 0.4
    excess = np.where(nlos, rng.uniform(0.2, 1.5, n), 0.0)
    links, times, r = _window(rng, excess)
    model = LinkExcess(NlosConfig())
    w, off, _ = _weigh(model, links, times, r, share=0.4)
    assert np.median(off[~nlos]) < 0.05
    assert np.median(w[nlos & (excess > 0.8)]) < 0.2


def test_a_mean_its_ends_uncertainty_explains_is_mostly_not_an_excess() -> None:
    """One link 0.3 m long throughout: an excess if its ends are known to a centimetre; if
    they are known to 0.5 m, most of it is theirs (without this, a node that entered badly
    kept its error as an excess: tests/test_nlos_mixture.py's run with it on)."""
    rng = np.random.default_rng(9)
    excess = np.concatenate([np.full(200, 0.3), np.zeros(600)])
    links, times, r = _window(rng, excess)
    _, sure, _ = _weigh(LinkExcess(NlosConfig()), links, times, r, spread=0.01**2)
    _, unsure, _ = _weigh(LinkExcess(NlosConfig()), links, times, r, spread=0.5**2)
    assert np.median(sure[:200]) == pytest.approx(0.3, abs=0.05)
    assert np.median(unsure[:200]) < 0.5 * np.median(sure[:200])


def test_the_prediction_decays_to_none_and_an_unknown_link_has_none() -> None:
    rng = np.random.default_rng(8)
    excess = np.concatenate([np.full(200, 0.8), np.zeros(600)])
    links, times, r = _window(rng, excess)
    model = LinkExcess(NlosConfig())
    _weigh(model, links, times, r)
    now, _ = model.predict("n0", "uav", 40.0)
    later, var = model.predict("uav", "n0", 40.0 + 20.0 * model.tau_s)
    assert now == pytest.approx(0.8, abs=0.1)
    assert later < 1e-6 and var == pytest.approx(model.var)
    assert model.predict("uav", "elsewhere", 1.0) == (0.0, model.var)


def test_a_residual_that_is_not_a_number_informs_nothing_and_breaks_nothing() -> None:
    rng = np.random.default_rng(10)
    links, times, r = _window(rng, np.zeros(len(LINKS) * 200))
    r[[3, 250]] = [np.nan, np.inf]
    model = LinkExcess(NlosConfig())
    w, off, sig = _weigh(model, links, times, r)
    assert np.isfinite(model.var) and np.isfinite(model.share)
    assert np.all(np.isfinite(off)) and np.all(np.isfinite(sig)) and np.all(np.isfinite(w))
    assert off[3] == 0.0 and w[3] < 1e-6
    assert np.all(np.isfinite(model.predict("uav", "n0", 41.0)))


def test_no_ranges_is_no_answer() -> None:
    model = LinkExcess(NlosConfig())
    none = np.zeros(0)
    w, off, sig = model.weigh([], none, none, none, none, none, 0.5, 0.01, 20)
    assert len(w) == len(off) == len(sig) == 0
