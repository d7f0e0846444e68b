"""The evaluator against estimates with known errors."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.eval import evaluate, format_table
from fgloc.measurements import Estimate, Truth


def _truth() -> list[Truth]:
    out = []
    for t in np.arange(0.0, 10.0, 0.1):
        out.append(Truth(float(t), "still", (5.0, 5.0, 1.0), group="static"))
        out.append(Truth(float(t), "walker", (float(t), 0.0, 1.0), group="walking"))
    return out


def test_errors_are_measured_against_interpolated_truth() -> None:
    ests = [Estimate(float(t), "walker", (t + 0.05 + 1.0, 0.0, 1.0)) for t in np.arange(0, 10, 0.5)]
    ests += [
        Estimate(float(t), "still", (5.0, 5.0 + 3.0, 1.0 + 4.0)) for t in np.arange(0, 10, 0.5)
    ]
    res = evaluate(ests, _truth(), span=(0.0, 9.9)).by_group()
    assert res["walking"].h_median == pytest.approx(1.05)
    assert res["static"].h_median == pytest.approx(3.0)
    assert res["static"].d3_median == pytest.approx(5.0)


def test_coverage_counts_the_time_a_node_is_tracked() -> None:
    ests = [Estimate(float(t), "walker", (t, 0.0, 1.0)) for t in np.arange(0, 5, 0.2)]
    res = evaluate(ests, _truth(), span=(0.0, 9.9)).by_group()
    assert res["walking"].coverage == pytest.approx(0.55, abs=0.03)
    assert res["static"].coverage == 0.0
    assert np.isnan(res["static"].h_median)
    assert "walking" in format_table(evaluate(ests, _truth()))


def test_groups_are_guessed_from_motion_without_labels() -> None:
    truth = [Truth(t.t, t.id, t.xyz) for t in _truth()]
    res = evaluate([], truth).by_group()
    assert set(res) == {"static", "mobile"}
