"""The batch's final solve: interpolated ranges re-weighed at the solution (IRLS), and NLOS
(long) ranges given the narrower kernel."""

from __future__ import annotations

import numpy as np
import pytest

from factors import asymmetric_huber_weight, huber_weight
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Range, Record
from fgloc.estimator.batch import BatchSmoother
from fgloc.pipeline.loop import SYSTEMS
from tests.helpers import anchors_square, static_ranges

TRUE_P = (8.0, 6.0, 1.0)
# the round-by-round smoother's final solve is what these test: the tag ranges anchors only,
# which `fgloc.estimator.anchored` would otherwise take (it gives a still node back to this
# smoother once solved: tests/test_anchored.py)
ROUND_BY_ROUND = {"enabled": False}


def test_the_long_kernel_applies_to_long_ranges_only() -> None:
    assert asymmetric_huber_weight(-0.3, 0.1, 1.5, 0.75) == huber_weight(-0.3, 0.1, 1.5)
    assert asymmetric_huber_weight(0.3, 0.1, 1.5, 0.75) == pytest.approx(0.25)
    assert asymmetric_huber_weight(0.05, 0.1, 1.5, 0.75) == 1.0


def _log_with_nlos_bursts(seed: int = 0) -> list[Record]:
    """A static node ranging four anchors in turn, one every 0.05 s (so three in four of its
    ranges fall between keyframes and are interpolated); the ranges to one anchor run 1.5 m
    long for 2 s in every 6 s (NLOS episodes)."""
    anchors = anchors_square()
    records: list[Record] = list(anchors)
    ticks = np.arange(200)
    for i, anchor in enumerate(anchors):
        times = 0.2 * ticks + 0.05 * ((ticks + i) % len(anchors))  # each anchor first in turn
        ranges = static_ranges("tag", TRUE_P, [anchor], times, 0.05, seed + i)
        for r in ranges:
            assert isinstance(r, Range)
            if r.b == "a0" and (r.t % 6.0) < 2.0:
                r = Range(r.t, r.a, r.b, r.range + 1.5, r.sigma)
            records.append(r)
    return sorted(records, key=lambda r: getattr(r, "t", -1.0))


def _error_m(
    records: list[Record], refine_passes: int, long_kernel_k: float = 0.75
) -> tuple[float, dict[str, int]]:
    config = EstimatorConfig.model_validate(
        {
            "batch": {"refine_passes": refine_passes},
            "range": {"long_kernel_k": long_kernel_k},
            "anchored": ROUND_BY_ROUND,
        }
    )
    result = BatchSmoother(config, plugins=SYSTEMS).smooth(records)
    late = [e for e in result.estimates if e.id == "tag" and e.t > 10.0]
    errors = [np.linalg.norm(np.subtract(e.xyz, TRUE_P)[:2]) for e in late]
    return float(np.median(errors)), result.counts


def test_the_final_solve_reweighs_nlos_ranges_and_is_more_accurate() -> None:
    records = _log_with_nlos_bursts()
    before, _ = _error_m(records, refine_passes=0)
    after, counts = _error_m(records, refine_passes=5)
    assert counts["re-weighed: interpolated range (final solve)"] > 0
    assert after < 0.6 * before  # measured: 0.19 -> 0.093 m


def test_the_narrower_kernel_on_long_ranges_beats_a_symmetric_one_under_nlos() -> None:
    records = _log_with_nlos_bursts()
    asymmetric, _ = _error_m(records, refine_passes=5)
    symmetric, _ = _error_m(records, refine_passes=5, long_kernel_k=1.5)
    assert asymmetric < 0.85 * symmetric  # measured: 0.093 vs 0.125 m


def test_ranges_the_causal_gate_dropped_are_judged_again_at_the_smoothed_solution(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With the causal gate made absurdly tight, most good ranges are dropped as they come;
    the smoother takes back those that fit its solution, solve after solve."""
    records = _log_with_nlos_bursts()
    monkeypatch.setattr("fgloc.estimator.gate.GATE_CHI2_1DOF", 0.05)
    causal_only, _ = _error_m(records, refine_passes=0)
    judged_again, counts = _error_m(records, refine_passes=5)
    dropped = counts["dropped: range failing the innovation chi-square test"]
    readmitted = counts["re-admitted: gated range fitting the smoothed solution"]
    assert dropped > 100 and readmitted > 0.6 * dropped  # measured 451 of 591
    assert judged_again < 0.15 * causal_only  # measured 3.02 -> 0.30 m


def test_a_marginal_that_fails_at_the_solution_falls_back_and_is_counted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A Bayes tree's marginal of a key near an indeterminate part raises only when
    asked for (met on a chunk of a 300 s log). The estimate keeps the causal pass's marginal."""

    class Failing:
        def __init__(self, *args: object) -> None:
            pass

        def marginalCovariance(self, key: int) -> np.ndarray:
            raise RuntimeError("Indeterminate linear system detected")

    monkeypatch.setattr("fgloc.estimator.final_marginals.final_tree", Failing)
    config = EstimatorConfig.model_validate({"anchored": ROUND_BY_ROUND})
    result = BatchSmoother(config, plugins=SYSTEMS).smooth(_log_with_nlos_bursts())
    tag = [e for e in result.estimates if e.id == "tag"]
    assert tag and all(e.cov is not None for e in tag)
    assert result.counts["marginals of the final solve unavailable (keys)"] > 0
