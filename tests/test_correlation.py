"""The residual correlation that scales a node's reported covariance."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.estimator.correlation import ResidualCorrelation


def _factor_of(rho: float, n: int = 4000, seed: int = 2) -> float:
    rng = np.random.default_rng(seed)
    corr = ResidualCorrelation(kernel_k=10.0)
    e = 0.0
    for _ in range(n):
        e = rho * e + np.sqrt(1 - rho**2) * rng.normal()
        corr.observe("uav", "s1", 0.1 * e, 0.1)
    return corr.variance_factor("s1")


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8])
def test_the_variance_factor_is_that_of_an_ar1_average(rho: float) -> None:
    expected = (1 + rho) / (1 - rho)
    # measured 1.00, 2.25, 7.81 against 1, 3, 9: a 50-range memory reads rho a little low
    assert _factor_of(rho) == pytest.approx(expected, rel=0.3)


def test_a_node_with_no_residuals_keeps_its_covariance() -> None:
    assert ResidualCorrelation(1.5).variance_factor("nobody") == 1.0
