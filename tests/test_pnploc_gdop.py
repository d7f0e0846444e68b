"""GDOP of TDoA pairs and the choice of anchors by it (PnPLoc §II-E)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from factors.tdoa import tdoa_residual
from fgloc.systems.pnploc.gdop import best_anchor_subset, gdop, position_cov, tdoa_gradients

SQUARE = {
    "a0": np.array([0.0, 0.0, 2.0]),
    "a1": np.array([20.0, 0.0, 2.5]),
    "a2": np.array([20.0, 20.0, 2.0]),
    "a3": np.array([0.0, 20.0, 3.0]),
}


def _ends(anchors: dict[str, np.ndarray], pairs: list[tuple[str, str]]) -> tuple[np.ndarray, ...]:
    return np.array([anchors[a] for a, _ in pairs]), np.array([anchors[b] for _, b in pairs])


def test_gradient_is_the_tdoa_residuals_jacobian() -> None:
    tag = np.array([7.0, 12.0, 1.2])
    world_a, world_b = _ends(SQUARE, [("a0", "a1"), ("a2", "a3")])
    grad = tdoa_gradients(tag, world_a, world_b)
    for row, (pa, pb) in enumerate(zip(world_a, world_b, strict=True)):
        _, H_tag, _, _ = tdoa_residual(tag, pa, pb, 0.0)
        np.testing.assert_allclose(grad[row], H_tag[0], atol=1e-12)


def test_covariance_matches_monte_carlo_least_squares() -> None:
    """At the linearisation point, (HᵀH/σ²)⁻¹ is the spread of the linearised estimate."""
    rng = np.random.default_rng(0)
    tag = np.array([6.0, 9.0, 1.2])
    pairs = list(itertools.combinations(SQUARE, 2))
    world_a, world_b = _ends(SQUARE, pairs)
    cov = position_cov(tag, world_a, world_b, 0.1, height_known=True)
    assert cov is not None
    grad = tdoa_gradients(tag, world_a, world_b)[:, :2]
    draws = np.array(
        [np.linalg.lstsq(grad, rng.normal(0, 0.1, len(pairs)), rcond=None)[0] for _ in range(4000)]
    )
    np.testing.assert_allclose(np.cov(draws.T), cov, rtol=0.08, atol=1e-5)


def test_gdop_grows_outside_the_hull_and_is_infinite_when_undetermined() -> None:
    pairs = list(itertools.combinations(SQUARE, 2))
    world_a, world_b = _ends(SQUARE, pairs)
    inside = gdop(np.array([10.0, 10.0, 1.2]), world_a, world_b, height_known=True)
    outside = gdop(np.array([60.0, 10.0, 1.2]), world_a, world_b, height_known=True)
    assert outside > 5 * inside
    one = _ends(SQUARE, [("a0", "a1")])
    assert gdop(np.array([10.0, 10.0, 1.2]), *one, height_known=True) == float("inf")


@pytest.mark.parametrize("max_anchors", [3, 4, 5])
def test_best_subset_is_the_exhaustive_minimum_and_dropping_finds_a_fixing_set(
    max_anchors: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(max_anchors)
    anchors = {f"a{k}": np.array([*rng.uniform(0, 30, 2), rng.uniform(1.5, 3.0)]) for k in range(8)}
    pairs = [p for p in itertools.combinations(sorted(anchors), 2) if rng.random() < 0.6]
    tag = np.array([15.0, 15.0, 1.2])
    choice = best_anchor_subset(tag, anchors, pairs, max_anchors, height_known=True)
    assert len(choice.anchors) == max_anchors
    assert all(a in choice.anchors and b in choice.anchors for a, b in choice.pairs)
    for subset in itertools.combinations(sorted({n for p in pairs for n in p}), max_anchors):
        used = [p for p in pairs if p[0] in subset and p[1] in subset]
        if used:
            assert gdop(tag, *_ends(anchors, used), height_known=True) >= choice.gdop - 1e-12
    monkeypatch.setattr("fgloc.systems.pnploc.gdop.MAX_SUBSETS", 0)
    dropped = best_anchor_subset(tag, anchors, pairs, max_anchors, height_known=True)
    assert len(dropped.anchors) == max_anchors
    assert choice.gdop <= dropped.gdop < float("inf")
