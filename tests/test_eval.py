"""The evaluator against estimates with known errors and known covariances."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.records import Estimate, Truth
from fgloc.eval.metrics import CHI2_95, evaluate, format_table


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


def test_anchors_are_left_out_of_coverage_and_counted() -> None:
    """A Locate3D truth holds its anchors too: not estimated, not uncovered (it said 57 %)."""
    anchor = [Truth(float(t), "a1", (0.0, 0.0, 2.0), group="static") for t in np.arange(0, 10, 0.1)]
    truth = [*_truth(), *anchor]
    ests = [Estimate(float(t), "still", (5.0, 5.0, 1.0)) for t in np.arange(0, 10, 0.1)]
    assert evaluate(ests, truth, (0.0, 9.9)).by_group()["static"].coverage == pytest.approx(0.5)
    result = evaluate([*ests, Estimate(1.0, "a1", (0, 0, 2))], truth, (0.0, 9.9), anchors={"a1"})
    static = result.by_group()["static"]
    assert static.coverage == pytest.approx(1.0) and static.nodes == 1 and static.estimates == 100
    assert result.anchors_left_out == 1 and result.no_truth == 0
    assert "left out, anchors (not estimated, not counted in coverage): 1 nodes" in format_table(
        result
    )


def test_groups_are_guessed_from_motion_without_labels() -> None:
    truth = [Truth(t.t, t.id, t.xyz) for t in _truth()]
    res = evaluate([], truth).by_group()
    assert set(res) == {"static", "mobile"}


def _estimates_with_covariances(
    n: int, reported_scale: float, seed: int = 0
) -> tuple[list[Estimate], list[Truth]]:
    """A walker's estimates whose errors are drawn from covariances P, reporting scale * P."""
    rng = np.random.default_rng(seed)
    truth = [
        Truth(float(t), "walker", (float(t), 2.0, 1.0), group="walking")
        for t in np.arange(0.0, 10.0, 0.1)
    ]
    ests = []
    for t in rng.uniform(0.0, 9.9, n):
        a = rng.normal(0.0, 1.0, (3, 3)) * np.array([0.8, 0.3, 0.5])
        P = a @ a.T + 0.01 * np.eye(3)  # anisotropic and correlated
        err = rng.multivariate_normal(np.zeros(3), P)
        cov = tuple(tuple(float(v) for v in row) for row in reported_scale * P)
        ests.append(Estimate(float(t), "walker", (t + err[0], 2.0 + err[1], 1.0 + err[2]), cov))
    return ests, truth


def test_honest_covariances_cover_95_percent_with_nees_at_its_degrees_of_freedom() -> None:
    ests, truth = _estimates_with_covariances(4000, 1.0)
    c = evaluate(ests, truth).by_group()["walking"]
    assert (c.with_cov, c.no_cov) == (4000, 0)
    assert c.in95_h == pytest.approx(0.95, abs=0.012)
    assert c.in95_3d == pytest.approx(0.95, abs=0.012)
    assert c.nees_h == pytest.approx(2.0, abs=0.12)
    assert c.nees_3d == pytest.approx(3.0, abs=0.15)


def test_overconfident_covariances_fail_the_consistency_check() -> None:
    ests, truth = _estimates_with_covariances(2000, 0.25)  # reports half the true sigma
    c = evaluate(ests, truth).by_group()["walking"]
    assert c.in95_h == pytest.approx(1 - np.exp(-CHI2_95[2] / 8), abs=0.04)  # about 53 %
    assert c.in95_3d < 0.6
    assert c.nees_h == pytest.approx(8.0, rel=0.1)
    assert c.nees_3d == pytest.approx(12.0, rel=0.1)


def test_estimates_without_a_usable_covariance_are_counted_and_left_out() -> None:
    ests, truth = _estimates_with_covariances(200, 1.0)
    singular = ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    extra = [Estimate(e.t, e.id, e.xyz) for e in ests[:30]]
    extra += [Estimate(e.t, e.id, (e.xyz[0] + 50.0, *e.xyz[1:]), singular) for e in ests[:5]]
    c = evaluate(ests + extra, truth).by_group()["walking"]
    assert (c.estimates, c.with_cov, c.no_cov) == (235, 200, 35)
    assert c.nees_h < 3.0  # the 50 m errors with a singular covariance did not count
    none = evaluate(extra[:30], truth).by_group()["walking"]
    assert none.with_cov == 0 and np.isnan(none.nees_h) and np.isnan(none.in95_3d)


def test_rmse_and_the_table_of_consistency() -> None:
    ests = [Estimate(float(t), "still", (5.0 + 1.0, 5.0, 1.0)) for t in np.arange(0, 5, 0.5)]
    ests += [Estimate(float(t), "still", (5.0, 5.0 - 3.0, 1.0)) for t in np.arange(5, 10, 0.5)]
    res = evaluate(ests, _truth(), span=(0.0, 9.9))
    assert res.by_group()["static"].h_rmse == pytest.approx(np.sqrt(5.0))
    assert res.by_group()["static"].h_median == pytest.approx(2.0)
    table = format_table(res)
    assert "h_rmse" in table and "NEES h" in table and "in95 h" in table
    assert max(len(line) for line in table.splitlines()) <= 100
    static_row = next(r for r in table.splitlines()[-3:] if r.startswith("static"))
    assert static_row.split()[1:] == ["0", "20", "-", "-", "-", "-"]


def test_heading_error_is_measured_along_the_shorter_arc() -> None:
    truth = [Truth(float(t), "w", (float(t), 0.0, 0.0), yaw=np.pi - 0.01) for t in range(10)]
    ests = [
        Estimate(float(t), "w", (float(t), 0.0, 0.0), rpy=(0.0, 0.0, -np.pi + 0.02))
        for t in range(10)
    ]
    ests += [Estimate(0.5, "w", (0.5, 0.0, 0.0))]  # no orientation: left out of heading
    c = evaluate(ests, truth).by_group()["mobile"]
    assert c.heading_n == 10
    assert c.heading_median_deg == pytest.approx(np.degrees(0.03))
    assert "heading" in format_table(evaluate(ests, truth))
    assert "heading" not in format_table(evaluate(ests, _truth()))


def test_estimates_of_nodes_without_truth_are_skipped_and_counted() -> None:
    ests = [Estimate(float(t), "ghost", (0.0, 0.0, 0.0)) for t in range(4)]
    ests += [Estimate(1.0, "still", (5.0, 5.0, 1.0))]
    res = evaluate(ests, _truth())
    assert (res.no_truth, res.no_truth_nodes) == (4, 1)
    assert res.by_group()["static"].estimates == 1
    assert "no truth for their node: 4 estimates (1 node ids)" in format_table(res)
