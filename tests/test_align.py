"""Rigid and yaw alignment of estimates onto the truth, frame by frame, and `fgloc eval --align`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.core.records import Estimate, Truth
from fgloc.eval.align import AlignMode, align_estimates, fit_rigid, fit_yaw, format_fits
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import write_log


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(roll: float) -> np.ndarray:
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _scene(
    points: np.ndarray, R: np.ndarray, t: np.ndarray, frame: str | None = None, prefix: str = "n"
) -> tuple[list[Estimate], list[Truth]]:
    """One static node per point: truth there, its estimate where truth = R est + t puts it."""
    extra = {} if frame is None else {"frame": frame}
    truth, ests = [], []
    for i, p in enumerate(points):
        est_p = R.T @ (p - t)
        truth.append(Truth(0.0, f"{prefix}{i}", tuple(map(float, p)), group="static"))
        ests.append(Estimate(0.0, f"{prefix}{i}", tuple(map(float, est_p)), extra=dict(extra)))
    return ests, truth


def _max_error(ests: list[Estimate], truth: list[Truth]) -> float:
    where = {r.id: np.array(r.xyz) for r in truth}
    return max(float(np.linalg.norm(np.array(e.xyz) - where[e.id])) for e in ests)


coords = st.floats(-50.0, 50.0, allow_nan=False)
points_st = st.integers(3, 12).flatmap(lambda n: arrays(float, (n, 3), elements=coords))
quat_st = arrays(float, 4, elements=st.floats(-1.0, 1.0)).filter(lambda q: np.linalg.norm(q) > 0.1)
shift_st = arrays(float, 3, elements=st.floats(-500.0, 500.0))


def _spread_across_line(p: np.ndarray) -> float:
    return float(np.linalg.svd(p - p.mean(axis=0), compute_uv=False)[1] / np.sqrt(len(p)))


@settings(max_examples=60, deadline=None)
@given(points_st, quat_st, shift_st)
def test_a_rotated_and_shifted_copy_of_the_truth_aligns_back_to_zero_error(
    points: np.ndarray, q: np.ndarray, shift: np.ndarray
) -> None:
    assume(_spread_across_line(points) > 0.5)
    ests, truth = _scene(points, _rotation(q), shift)
    aligned, fits = align_estimates(ests, truth, AlignMode.rigid)
    assert [f.status for f in fits] == ["aligned"]
    assert _max_error(aligned, truth) < 1e-9
    assert np.allclose(fits[0].R, _rotation(q), atol=1e-9)
    assert evaluate(aligned, truth).by_group()["static"].d3_median < 1e-9


@settings(max_examples=60, deadline=None)
@given(points_st, points_st)
def test_a_reflection_is_never_returned(a: np.ndarray, b: np.ndarray) -> None:
    n = min(len(a), len(b))
    R, _ = fit_rigid(a[:n], b[:n])
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_a_mirror_image_gets_the_best_proper_rotation_not_the_mirror() -> None:
    truth_p = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0], [1.0, 1.0, 2.0]])
    mirrored = truth_p * [-1.0, 1.0, 1.0]
    R, t = fit_rigid(mirrored, truth_p)
    assert np.linalg.det(R) == pytest.approx(1.0)

    def cost(R: np.ndarray) -> float:  # with the best translation for that R
        r = mirrored @ R.T
        return float(np.sum((r - r.mean(axis=0) - truth_p + truth_p.mean(axis=0)) ** 2))

    assert np.allclose(t, truth_p.mean(axis=0) - R @ mirrored.mean(axis=0))
    rng = np.random.default_rng(0)
    assert all(cost(R) <= cost(_rotation(q)) + 1e-9 for q in rng.normal(size=(500, 4)))


def test_yaw_mode_recovers_a_yaw_and_shift_exactly() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-20, 20, (6, 3))
    shift = np.array([12.0, -7.0, 1.5])
    ests, truth = _scene(points, _rz(2.5), shift, frame="local:0")
    aligned, fits = align_estimates(ests, truth, AlignMode.yaw)
    assert fits[0].status == "aligned"
    assert np.allclose(fits[0].R, _rz(2.5), atol=1e-12) and np.allclose(fits[0].t, shift)
    assert fits[0].angle_deg == pytest.approx(np.degrees(2.5))
    assert _max_error(aligned, truth) < 1e-9


def test_yaw_mode_does_not_rotate_about_x_or_y() -> None:
    points = np.random.default_rng(2).uniform(-20, 20, (8, 3))
    R, _ = fit_yaw(points @ _rx(0.3).T, points)  # a roll the rigid fit would undo
    assert np.allclose(R[2], [0.0, 0.0, 1.0]) and np.allclose(R[:, 2], [0.0, 0.0, 1.0])
    assert np.allclose(fit_rigid(points @ _rx(0.3).T, points)[0], _rx(-0.3))


def _three_frames() -> tuple[list[Estimate], list[Truth]]:
    rng = np.random.default_rng(3)
    a, ta = _scene(rng.uniform(-9, 9, (5, 3)), _rz(1.0), np.array([3.0, 0, 0]), "local:0", "a")
    b, tb = _scene(rng.uniform(-9, 9, (4, 3)), _rz(-2.0), np.array([0, 40.0, 2]), "local:1", "b")
    w, tw = _scene(rng.uniform(-9, 9, (4, 3)), np.eye(3), np.array([0.5, 0, 0]), "world", "w")
    return a + b + w, ta + tb + tw


def test_each_frame_gets_its_own_transform_and_world_is_left_alone() -> None:
    ests, truth = _three_frames()
    aligned, fits = align_estimates(ests, truth, AlignMode.rigid)
    assert [(f.frame, f.status) for f in fits] == [
        ("local:0", "aligned"),
        ("local:1", "aligned"),
        ("world", "kept"),
    ]
    assert fits[0].angle_deg == pytest.approx(np.degrees(1.0))
    assert fits[1].angle_deg == pytest.approx(np.degrees(2.0))
    assert _max_error(aligned[:9], truth[:9]) < 1e-9
    assert aligned[9:] == ests[9:]  # world: still 0.5 m off
    everything, fits = align_estimates(ests, truth, AlignMode.rigid_all)
    assert fits[2].status == "aligned" and _max_error(everything, truth) < 1e-9


def test_too_few_points_are_reported_and_scored_unaligned() -> None:
    line = np.array([[0.0, 0, 0], [1.0, 1, 0], [2.0, 2, 0], [3.0, 3, 0]])
    ests, truth = _scene(line, _rz(0.4), np.array([1.0, 2, 3]), "local:0")
    two, truth2 = _scene(line[:2], _rz(0.4), np.zeros(3), "local:1", "m")
    aligned, fits = align_estimates(ests + two, truth + truth2, AlignMode.rigid)
    assert [f.status for f in fits] == ["too few", "too few"]
    assert aligned == ests + two
    text = format_fits(fits, AlignMode.rigid)
    assert "frame local:0: not aligned, 4 matched points, need 3 not on one line" in text
    assert "0 frames aligned, 2 with too few points" in text
    _, yaw_fits = align_estimates(ests + two, truth + truth2, AlignMode.yaw)
    assert [f.status for f in yaw_fits] == ["aligned", "aligned"]  # a line fixes a yaw
    _, yaw_fits = align_estimates(two[:1], truth2, AlignMode.yaw)
    assert yaw_fits[0].status == "too few"


def test_estimates_without_truth_or_frame_take_no_part_in_the_fit() -> None:
    points = np.random.default_rng(4).uniform(-9, 9, (5, 3))
    ests, truth = _scene(points, _rz(0.7), np.array([1.0, 1, 0]))  # no frame field
    ghost = Estimate(0.0, "ghost", (100.0, 100.0, 0.0))
    aligned, fits = align_estimates([*ests, ghost], truth, AlignMode.rigid)
    assert (fits[0].frame, fits[0].points, fits[0].estimates) == (None, 5, 6)
    assert _max_error(aligned[:5], truth) < 1e-9
    assert evaluate(aligned, truth).no_truth == 1


def test_covariance_and_heading_turn_with_the_positions() -> None:
    points = np.random.default_rng(5).uniform(-9, 9, (5, 3))
    ests, truth = _scene(points, _rz(np.pi / 2), np.zeros(3), "local:0")
    cov = ((4.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    ests = [Estimate(e.t, e.id, e.xyz, cov, rpy=(0.1, 0.0, 0.2), extra=e.extra) for e in ests]
    truth = [Truth(r.t, r.id, r.xyz, yaw=0.2 + np.pi / 2, group=r.group) for r in truth]
    aligned, _ = align_estimates(ests, truth, AlignMode.yaw)
    assert np.allclose(aligned[0].cov, np.diag([1.0, 4.0, 1.0]))
    assert aligned[0].rpy == pytest.approx((0.1, 0.0, 0.2 + np.pi / 2))
    assert evaluate(aligned, truth).by_group()["static"].heading_median_deg < 1e-9
    assert evaluate(ests, truth).by_group()["static"].heading_median_deg == pytest.approx(90.0)


def test_cli_eval_align_prints_the_fits_then_the_table(tmp_path: Path) -> None:
    ests, truth = _three_frames()
    write_log(tmp_path / "estimates.jsonl", ests)
    write_log(tmp_path / "truth.jsonl", truth)
    args = ["eval", str(tmp_path / "estimates.jsonl"), str(tmp_path / "truth.jsonl")]
    result = CliRunner().invoke(app, [*args, "--align", "rigid"])
    assert result.exit_code == 0, result.output
    assert "frame local:1: rotated 114.59 deg about (0.00, 0.00, -1.00)" in result.output
    assert "frame world: left as it is (4 estimates)" in result.output
    assert "2 frames aligned, 0 with too few points" in result.output
    static = next(r for r in result.output.splitlines() if r.startswith("static"))
    assert float(static.split()[3]) == pytest.approx(0.0)  # h_med: the world node's 0.5 m ...
    plain = CliRunner().invoke(app, args)
    assert plain.exit_code == 0 and "frame" not in plain.output
    assert CliRunner().invoke(app, [*args, "--align", "mirror"]).exit_code != 0
