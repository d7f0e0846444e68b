"""The Plaza importer: exact records from tiny files in the data set's own format, malformed
input counted or refused, and the committed logs against gtsam's copy of the data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.io import savemat

from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.core.records import Anchor, Odometry, Range, Record, Truth
from fgloc.io.logformat import read_log
from fgloc.io.plaza import gtsam_data_dir, import_plaza
from fgloc.pipeline.loop import SYSTEMS

DATASETS = Path(__file__).resolve().parents[1] / "datasets" / "plaza"
GT = [[10.0, 0.0, 0.0, 0.1], [10.5, 0.0, 0.0, 0.1], [11.0, 1.0, 0.0, 0.1], [11.5, 3.0, 0.5, 0.6]]
TL = [[0.0, 1.0, 2.0], [5.0, -3.0, 4.0]]
# a standstill step (0.001 rad in 0.5 s sets the yaw-rate sigma to 0.002 rad/s), then motion
DR = ["10.0 0.0 0.0", "10.5 0.0 0.001", "11.0 1.0 0.0", "11.5 2.0 0.5"]
TD = ["10.7 2 5 3.0", "10.2 2 0 4.0"]  # out of order, as in Plaza1's TD file


def write_plaza(folder: Path, dr: list[str], td: list[str], stem: str = "Plaza1") -> Path:
    """Files in the layout of gtsam's Data folder: tab-separated text, and GT and TL in a .mat."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stem}_DR.txt").write_text("".join(f"  {s.replace(' ', chr(9))}\t\n" for s in dr))
    (folder / f"{stem}_TD.txt").write_text("".join(f"  {s.replace(' ', chr(9))}\t\n" for s in td))
    savemat(folder / f"{stem}_.mat", {"GT": np.array(GT), "TL": np.array(TL)})
    return folder


def read_pair(out: Path) -> tuple[list[Record], list[Record]]:
    log, log_report = read_log(out / "log.jsonl.gz", strict=True)
    truth, _ = read_log(out / "truth.jsonl.gz", strict=True)
    assert log_report.bad == 0
    return log, truth


def test_tiny_files_become_exactly_these_records(tmp_path: Path) -> None:
    report = import_plaza("Plaza1", tmp_path / "out", write_plaza(tmp_path / "data", DR, TD))
    log, truth = read_pair(tmp_path / "out")
    assert log[:6] == [
        Anchor("beacon0", (1.0, 2.0, 0.0)),
        Anchor("beacon5", (-3.0, 4.0, 0.0)),
        Range(10.2, "vehicle", "beacon0", 4.0),
        Odometry(10.0, 10.5, "vehicle", (0.0, 0.0, 0.0), 0.001, 0.001, 0.001),
        Range(10.7, "vehicle", "beacon5", 3.0),
        Odometry(10.5, 11.0, "vehicle", (1.0, 0.0, 0.0), 0.0, 0.02, 0.001),
    ]
    turn = log[6]  # 2 m turning by 0.5 rad: the chord, along half the turn
    assert isinstance(turn, Odometry) and len(log) == 7
    assert (turn.t0, turn.t, turn.id, turn.dyaw, turn.sigma, turn.sigma_yaw) == (
        11.0,
        11.5,
        "vehicle",
        0.5,
        0.04,
        0.001,
    )
    assert turn.delta == pytest.approx((1.9378248, 0.4948079, 0.0))
    assert truth == [Truth(t, "vehicle", (x, y, 0.0), yaw, group="vehicle") for t, x, y, yaw in GT]
    assert report.yaw_rate_sigma == pytest.approx(0.002)
    assert report.skipped == 0
    assert dict(report.written) == {"anchor": 2, "range": 2, "odometry": 3, "truth": 4}


def test_plaza2_truth_yaw_points_along_body_x(tmp_path: Path) -> None:
    data = write_plaza(tmp_path / "data", DR, TD, stem="Plaza2")
    import_plaza("plaza2", tmp_path / "out", data)
    _, truth = read_pair(tmp_path / "out")
    yaws = [r.yaw for r in truth if isinstance(r, Truth)]
    assert yaws == pytest.approx([0.1 - math.pi, 0.1 - math.pi, 0.1 - math.pi, 0.6 - math.pi])


def test_malformed_lines_are_counted_not_fatal(tmp_path: Path) -> None:
    dr = [*DR[:2], "11.0 oops 0.0", "11.0 1.0", DR[2], "", DR[3], "12.0 1.0 nan", "11.9 1.0 0.0"]
    td = [*TD, "10.9 2 5", "11.1 2 9 5.0", "11.2 2 0 -1.0", "11.3 2 0 2.5"]
    report = import_plaza("plaza1", tmp_path / "out", write_plaza(tmp_path / "data", dr, td))
    log, _ = read_pair(tmp_path / "out")
    dr_report, td_report = report.sources
    assert dr_report.by_reason == {
        "not a number": 1,
        "expected 3 numbers": 1,
        "not finite": 1,
        "odometry step follows a skipped line": 2,  # 11.0 after the bad pair, 11.9 after nan
    }
    assert sorted(b.line_no for b in dr_report.first_bad) == [3, 4, 5, 8, 9]
    assert td_report.by_reason == {
        "expected 4 numbers": 1,
        "beacon not surveyed in TL": 1,
        "negative range": 1,
    }
    odometry = [(r.t0, r.t) for r in log if isinstance(r, Odometry)]
    assert odometry == [(10.0, 10.5), (11.0, 11.5)]  # the blank line does not break a step
    assert [r.t for r in log if isinstance(r, Range)] == [10.2, 10.7, 11.3]
    assert report.skipped == 8 and dr_report.records == 3 and td_report.records == 3
    assert "odometry step follows a skipped line" in report.summary()


def test_missing_or_broken_files_raise_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match=r"Plaza1_\.mat:0: no such file"):
        import_plaza("plaza1", tmp_path / "out", tmp_path)
    data = write_plaza(tmp_path / "data", DR, TD)
    savemat(data / "Plaza1_.mat", {"GT": np.array(GT)})
    with pytest.raises(LogFormatError, match="needs a variable TL"):
        import_plaza("plaza1", tmp_path / "out", data)
    (data / "Plaza1_.mat").write_text("not a MATLAB file\n")
    with pytest.raises(LogFormatError, match="not a readable MATLAB file"):
        import_plaza("plaza1", tmp_path / "out", data)
    with pytest.raises(ConfigError, match="plaza1"):
        import_plaza("plaza3", tmp_path / "out", data)


# --- the real data: gtsam's copy, and what is committed in datasets/plaza ---------------------

COUNTS = {
    "plaza1": {"anchor": 4, "odometry": 9656, "range": 3529, "truth": 9658},
    "plaza2": {"anchor": 4, "odometry": 4089, "range": 1816, "truth": 4091},
}
needs_gtsam_data = pytest.mark.skipif(
    not (gtsam_data_dir() / "Plaza1_DR.txt").is_file(), reason="gtsam ships without Data/"
)


@needs_gtsam_data
@pytest.mark.parametrize("name", sorted(COUNTS))
def test_committed_log_is_a_fresh_conversion(name: str, tmp_path: Path) -> None:
    report = import_plaza(name, tmp_path)
    assert report.skipped == 0 and dict(report.written) == COUNTS[name]
    fresh, committed = read_pair(tmp_path), read_pair(DATASETS / name)
    assert fresh == committed
    times = [r.t for r in committed[0] if isinstance(r, Odometry | Range)]
    assert times == sorted(times)


def _truth_arrays(truth: list[Record]) -> np.ndarray:
    return np.array([(r.t, *r.xyz[:2], r.yaw) for r in truth if isinstance(r, Truth)])


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_committed_log_agrees_with_its_truth(name: str) -> None:
    """Beacon IDs, time base and frames: ranges run ~7 % long at every beacon, the truth yaw
    points along the motion, and dead reckoning from the first truth pose stays near the truth."""
    log, truth = read_pair(DATASETS / name)
    T = _truth_arrays(truth)
    beacons = {r.id: np.array(r.xyz[:2]) for r in log if isinstance(r, Anchor)}
    for beacon, where in beacons.items():
        ranges = np.array([(r.t, r.range) for r in log if isinstance(r, Range) and r.b == beacon])
        xy = np.stack([np.interp(ranges[:, 0], T[:, 0], T[:, k]) for k in (1, 2)], axis=1)
        ratio = ranges[:, 1] / np.linalg.norm(xy - where, axis=1)
        assert 1.06 < np.median(ratio) < 1.08, beacon
    step = np.diff(T[:, 1:3], axis=0)
    moving = np.hypot(*step.T) > 0.05
    heading_error = np.angle(np.exp(1j * (np.arctan2(step[:, 1], step[:, 0]) - T[1:, 3])))
    assert abs(np.median(heading_error[moving])) < 0.05
    x, y, yaw = T[0, 1:]
    travelled, end = 0.0, T[0, 0]
    for r in log:  # dead reckoning over the first 100 m: a wrong sign or frame is off by 35+ m
        if isinstance(r, Odometry) and travelled < 100.0:
            x += math.cos(yaw) * r.delta[0] - math.sin(yaw) * r.delta[1]
            y += math.sin(yaw) * r.delta[0] + math.cos(yaw) * r.delta[1]
            yaw += r.dyaw or 0.0
            travelled, end = travelled + math.hypot(*r.delta), r.t
    truth_end = [np.interp(end, T[:, 0], T[:, k]) for k in (1, 2)]
    assert math.hypot(x - truth_end[0], y - truth_end[1]) < 12.0


# --- smoothing the real data: odometry as a pose graph, range scale and bias estimated -------


def test_plaza2_smooths_to_its_truth_with_the_range_scale_estimated() -> None:
    from fgloc.core.config import load_config
    from fgloc.estimator.batch import BatchSmoother
    from fgloc.eval.metrics import evaluate

    log, _ = read_log(DATASETS / "plaza2" / "log.jsonl.gz", strict=True)
    truth, _ = read_log(DATASETS / "plaza2" / "truth.jsonl.gz", strict=True)
    smoother = BatchSmoother(load_config(), plugins=SYSTEMS)
    result = smoother.smooth(log)
    stats = evaluate(result.estimates, truth, None).by_group()["vehicle"]  # type: ignore[arg-type]
    # measured 0.21 m RMSE at full coverage with the sigma scales fitted (0.24 m as declared;
    # plain LM with odometry, scale not estimated: 3.0), in95 91 % (84 % as declared)
    assert stats.h_rmse < 0.3
    assert stats.in95_h > 0.85
    assert stats.coverage > 0.99
    assert result.counts["range calibration refits"] >= 1
    assert {s.node_id: s.state for s in result.status}["vehicle"] == "tracking"


def _drive(
    n: int = 900, seed: int = 11
) -> tuple[list[Odometry], list[Range], dict[str, np.ndarray], list[tuple[float, float, float]]]:
    """A vehicle driving a loop among four beacons, its ranges 5 % long plus 0.3 m."""
    rng = np.random.default_rng(seed)
    corners = [(0, 0, 0), (40, 0, 0), (40, 30, 0), (0, 30, 0)]
    beacons = {f"b{i}": np.array(p, float) for i, p in enumerate(corners)}
    dt, speed = 0.2, 2.0  # 3 minutes: a 60 m circle, driven about twice
    yaw_rate = speed / 10.0
    poses = [(20.0, 5.0, 0.0)]
    odometry: list[Odometry] = []
    for k in range(n):
        x, y, th = poses[-1]
        poses.append(
            (x + speed * dt * math.cos(th), y + speed * dt * math.sin(th), th + yaw_rate * dt)
        )
        step = (speed * dt, 0.0, 0.0)
        odometry.append(Odometry(k * dt, (k + 1) * dt, "car", step, yaw_rate * dt, 0.01, 0.002))
    ranges: list[Range] = []
    for k in range(0, n + 1, 5):
        name = f"b{(k // 5) % 4}"
        d = float(np.hypot(poses[k][0] - beacons[name][0], poses[k][1] - beacons[name][1]))
        ranges.append(Range(k * dt, "car", name, 1.05 * d + 0.3 + rng.normal(0.0, 0.1)))
    return odometry, ranges, beacons, poses


def test_a_range_scale_is_found_and_undone_on_a_synthetic_drive() -> None:
    from fgloc.core.config import load_config
    from fgloc.estimator.posegraph import smooth_odometry_node

    odometry, ranges, beacons, poses = _drive()
    result = smooth_odometry_node("car", odometry, ranges, beacons, load_config())
    cal = result.calibration["b0"]
    assert cal.applied and cal.scale_sigma < 0.01
    assert abs(cal.scale - 1.05) < 3 * cal.scale_sigma + 1e-3
    errors = [
        np.hypot(e.xyz[0] - p[0], e.xyz[1] - p[1])
        for e, p in zip(result.estimates, poses, strict=True)
    ]
    assert float(np.median(errors)) < 0.3


def test_repeated_odometry_and_ranges_beyond_it_are_counted_not_driven() -> None:
    """Found by review: a log repeating its odometry drove the path twice; ranges after
    the odometry ended all pulled on its last pose."""
    from fgloc.core.config import load_config
    from fgloc.estimator.posegraph import smooth_odometry_node

    odometry, ranges, beacons, poses = _drive(n=300)
    late = [Range(r.t + 100.0, r.a, r.b, r.range) for r in ranges]
    result = smooth_odometry_node("car", odometry + odometry, ranges + late, beacons, load_config())
    assert result.counts["unused: odometry overlapping the previous record"] == 300
    assert result.counts["unused: range outside the node's odometry (or in a gap of it)"] == len(
        late
    )
    assert len(result.estimates) == len(poses)


def test_an_interrupted_smooth_keeps_its_pose_graphs_and_an_anchor_keeps_its_ranges() -> None:
    from fgloc.core.config import load_config
    from fgloc.estimator.batch import BatchSmoother

    odometry, ranges, beacons, _ = _drive(n=300)
    anchors = [Anchor(name, tuple(p)) for name, p in beacons.items()]  # type: ignore[arg-type]
    anchor_odometry = [Odometry(o.t0, o.t, "b0", (0.0, 0.0, 0.0), 0.0) for o in odometry[:5]]
    smoother = BatchSmoother(load_config(), plugins=SYSTEMS)
    result = smoother.smooth([*anchors, *anchor_odometry, *odometry, *ranges])
    assert result.counts["used: range (pose graph)"] == len(ranges)  # b0's odometry: unused
    partial = smoother.partial_estimates()
    assert sum(e.id == "car" for e in partial) == len(odometry) + 1
