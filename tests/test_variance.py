"""Variance components (`fgloc.estimator.variance`): the redundancies Hutchinson estimates
are the exact ones within their stated spread, and iterated on a problem whose true sigmas
are known, the scales find them from declarations ten times off either way."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgloc.estimator.variance import (
    PROBES,
    group_factors,
    noise_report,
    updated_scales,
    whitened_system,
)

TRUE_STEP, TRUE_FIX = 0.1, 0.5  # the random walk's step and the absolute fixes' sigmas (m)


def _walk(n: int = 400, seed: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0.0, 1.0, (n, 2)), axis=0)
    steps = np.diff(x, axis=0) + rng.normal(0.0, TRUE_STEP, (n - 1, 2))
    fixes = x + rng.normal(0.0, TRUE_FIX, (n, 2))
    return x, steps, fixes


def _graph(
    steps: np.ndarray, fixes: np.ndarray, sigma_step: float, sigma_fix: float
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    graph, values, labels = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    step_noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_step)
    fix_noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_fix)
    for i, z in enumerate(fixes):
        values.insert(i, np.asarray(z, float))
        graph.add(gtsam.PriorFactorPoint2(i, np.asarray(z, float), fix_noise))
        labels += [1, 1]
    for i, d in enumerate(steps):
        graph.add(gtsam.BetweenFactorPoint2(i, i + 1, np.asarray(d, float), step_noise))
        labels += [0, 0]
    return graph, values, np.array(labels)


def _solve(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
    return gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()


def test_the_estimated_redundancies_are_the_exact_ones_within_their_spread() -> None:
    _, steps, fixes = _walk(n=150)
    graph, values, labels = _graph(steps, fixes, TRUE_STEP, TRUE_FIX)
    values = _solve(graph, values)
    jac, _ = whitened_system(graph, values, len(labels))
    dense = jac.toarray()
    projector = np.eye(len(labels)) - dense @ np.linalg.solve(dense.T @ dense, dense.T)
    found = group_factors(graph, values, labels, ("step", "fix"))
    for g, group in enumerate(found):
        exact = float(np.trace(projector[np.ix_(labels == g, labels == g)]))
        assert abs(group.redundancy - exact) < 3 * np.sqrt(2 * exact / PROBES), (group, exact)
    # the redundancies add up to rows minus unknowns
    assert sum(f.redundancy for f in found) == pytest.approx(len(labels) - 2 * len(fixes), rel=0.05)


@pytest.mark.parametrize(("step_off", "fix_off"), [(10.0, 0.1), (0.1, 10.0), (1.0, 1.0)])
def test_iterated_scales_find_the_true_sigmas(step_off: float, fix_off: float) -> None:
    _, steps, fixes = _walk()
    declared = np.array([TRUE_STEP * step_off, TRUE_FIX * fix_off])
    scales = np.ones(2)
    values = None
    for _ in range(40):
        graph, start, labels = _graph(steps, fixes, *(declared * scales))
        values = _solve(graph, start if values is None else values)
        found = group_factors(graph, values, labels, ("step", "fix"))
        new = updated_scales(scales, found)
        if np.all(np.abs(new / scales - 1.0) < 1e-3):
            break
        scales = new
    sigmas = declared * scales
    assert sigmas[0] == pytest.approx(TRUE_STEP, rel=0.15)
    assert sigmas[1] == pytest.approx(TRUE_FIX, rel=0.15)
    report = noise_report(("step", "fix"), scales, found)
    assert report["fix"]["determined"] and report["step"]["redundancy"] > 10  # type: ignore[operator]


def test_marginal_covariances_are_gtsams() -> None:
    import gtsam

    from fgloc.estimator.variance import marginal_covariances

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    rng = np.random.default_rng(4)
    n = 30
    for i in range(n):
        values.insert(gtsam.symbol("x", i), gtsam.Pose2(0.1 * i, 0.0, 0.05 * i))
    graph.add(
        gtsam.PriorFactorPose2(
            gtsam.symbol("x", 0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
        )
    )
    step = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.02, 0.01]))
    for i in range(n - 1):
        graph.add(
            gtsam.BetweenFactorPose2(
                gtsam.symbol("x", i), gtsam.symbol("x", i + 1), gtsam.Pose2(0.1, 0.0, 0.05), step
            )
        )
    landmark, bias = gtsam.symbol("l", 0), gtsam.symbol("c", 0)
    values.insert(landmark, np.array([1.0, 2.0]))
    values.insert(bias, 0.1)
    graph.add(
        gtsam.PriorFactorPoint2(
            landmark, np.array([1.0, 2.0]), gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
        )
    )
    graph.add(gtsam.PriorFactorDouble(bias, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.3)))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.05)
    for i in range(n):
        r = float(rng.uniform(1.5, 3.0))
        graph.add(
            gtsam.RangeFactorWithTransformBias2D(
                gtsam.symbol("x", i), landmark, bias, r, noise, gtsam.Pose2(0.1, 0.2, 0.0)
            )
        )
    keys = [gtsam.symbol("x", 7), bias, landmark, gtsam.symbol("x", 29)]
    theirs = gtsam.Marginals(graph, values)
    for chain in (False, True):  # SuperLU's own ordering, and the chain's
        ours = marginal_covariances(graph, values, keys, chain=chain)
        for key, cov in zip(keys, ours, strict=True):
            np.testing.assert_allclose(cov, theirs.marginalCovariance(key), rtol=1e-6, atol=1e-12)
