"""Rigid bodies with several tags: the `body` record, the smoother's pose and calibration on a
seeded simulated trolley, and the LIAS importer on lines in the data set's own format."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from fgloc.core.config import load_config
from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.core.records import Anchor, Body, Range, Record, Truth
from fgloc.estimator.bodies import bodies_of, smooth_bodies
from fgloc.io.lias import import_lias, upright_yaw
from fgloc.io.logformat import read_log, write_records

ANCHORS = {
    "A0": (-3.0, 3.0, 1.0),
    "A1": (3.0, 3.0, 1.05),
    "A2": (3.0, -3.0, 1.0),
    "A3": (-3.0, -3.0, 0.95),
    "A4": (0.0, 3.2, 1.0),
    "A5": (0.0, -3.2, 1.0),
}
OFFSETS = {"T0": (-0.07, -0.14, 0.0), "T1": (-0.07, 0.14, 0.0), "T2": (0.2, 0.14, 0.0)}
ANCHOR_BIAS = {"A0": 0.10, "A1": 0.25, "A2": 0.15, "A3": 0.30, "A4": 0.05, "A5": 0.20}
TAG_BIAS = {"T0": 0.05, "T1": -0.02, "T2": 0.08}


def trolley(seed: int, duration_s: float = 20.0, hz: float = 20.0) -> tuple[list[Record], dict]:
    """A body driving a circle of 2 m at 0.4 m/s while turning with it, its tags ranging six
    anchors at about its height with a bias per anchor and per tag and 3 cm of noise."""
    rng = np.random.default_rng(seed)
    records: list[Record] = [Anchor(a, xyz) for a, xyz in ANCHORS.items()]
    records += [Body("trolley", tag, off, z=1.0) for tag, off in OFFSETS.items()]
    truth: dict[float, tuple[float, float, float]] = {}
    for t in np.arange(0.0, duration_s, 1.0 / hz):
        t = round(float(t), 6)
        phase = 0.2 * t
        x, y, yaw = 2.0 * math.cos(phase), 2.0 * math.sin(phase), phase + math.pi / 2
        truth[t] = (x, y, yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        for tag, (ox, oy, _) in OFFSETS.items():
            p = np.array([x + c * ox - s * oy, y + s * ox + c * oy, 1.0])
            for a, xyz in ANCHORS.items():
                d = float(np.linalg.norm(p - np.array(xyz)))
                r = d + ANCHOR_BIAS[a] + TAG_BIAS[tag] + rng.normal(0.0, 0.03)
                records.append(Range(t, a, tag, r, 0.1))
    return records, truth


def _errors(estimates: list, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    pos, yaw = [], []
    for e in estimates:
        x, y, th = truth[round(e.t, 6)]
        pos.append(math.hypot(e.xyz[0] - x, e.xyz[1] - y))
        yaw.append(abs(math.remainder(e.yaw - th, math.tau)))
    return np.array(pos), np.degrees(np.array(yaw))


@pytest.fixture(scope="module")
def calibrated() -> tuple[list[Record], dict, list[Record], list]:
    """The seeded trolley, and what the smoother makes of it with calibration (the default)."""
    records, truth = trolley(seed=3)
    rest, results = smooth_bodies(records, load_config(), Counter())
    return records, truth, rest, results


def test_a_body_is_solved_with_its_range_biases_from_the_ranges_alone(calibrated: tuple) -> None:
    _, truth, rest, results = calibrated
    assert [r for r in rest if isinstance(r, Range)] == []  # every range went to the body
    (result,) = results
    assert result.status.state == "tracking"
    pos, yaw = _errors(result.estimates, truth)
    # measured 0.010 m (p90 0.017) and 0.9 deg at the median on this seed; biases to 6 mm
    assert np.median(pos) < 0.03 and np.percentile(pos, 90) < 0.05
    assert np.median(yaw) < 3.0
    links = result.status.calibration["range_bias"]["links"]
    for name, entry in links.items():
        tag, anchor = name.split("-")
        assert entry["bias_m"] == pytest.approx(ANCHOR_BIAS[anchor] + TAG_BIAS[tag], abs=0.03)
        assert entry["determined"]
    # the range sigma fitted: 3 cm, against the 0.1 m declared (0.18 with the indoor extra)
    noise = result.status.calibration["noise_scale"]["range"]
    assert noise["scale"] * math.hypot(0.1, 0.15) == pytest.approx(0.03, rel=0.2)
    assert all(e.cov is not None and e.cov[2][2] < 1e-3 for e in result.estimates)  # z declared


def test_without_calibration_the_biases_move_the_body(calibrated: tuple) -> None:
    records, truth, _, (with_bias,) = calibrated
    off = load_config(body={"calibrate": False})
    (without,) = smooth_bodies(records, off, Counter())[1]
    assert "range_bias" not in without.status.calibration
    on_err, off_err = (
        np.median(_errors(with_bias.estimates, truth)[0]),
        np.median(_errors(without.estimates, truth)[0]),
    )
    assert on_err < 0.25 * off_err  # measured 0.010 against 0.18 m


def test_body_records_round_trip_and_conflicts_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    bodies = [Body("b", "T0", (0.1, 0.2, 0.0)), Body("b", "T1", (0.0, -0.2, 0.0), z=0.5)]
    with open(path, "w") as stream:
        write_records(stream, bodies)
    read, report = read_log(path)
    assert read == bodies and report.bad == 0
    counts: Counter[str] = Counter()
    found = bodies_of(
        [*bodies, Body("c", "T0", (0.0, 0.0, 0.0)), Body("b", "b", (0, 0, 0))], counts
    )
    assert set(found) == {"b"} and set(found["b"].offsets) == {"T0", "T1"}
    assert found["b"].z == 0.5
    assert counts["unused: body record of a tag already on a body"] == 1
    assert counts["unused: body record naming a body as its tag"] == 1


def test_a_body_with_too_few_ranges_is_pending_with_its_reason() -> None:
    records: list[Record] = [Anchor("A0", (0.0, 0.0, 0.0)), Body("b", "T0", (0.0, 0.0, 0.0))]
    records += [Range(0.0, "A0", "T0", 1.0), Range(0.1, "T0", "X9", 1.0)]
    counts: Counter[str] = Counter()
    _, (result,) = smooth_bodies(records, load_config(), counts)
    assert result.status.state == "pending" and "not localisable" in result.status.reason
    assert counts["unused: range from a body's tag to a node that is not an anchor"] == 1


# -- the LIAS importer ------------------------------------------------------------------------

UWB = [
    "2022-08-15 9:42:24.766," + ",".join(["3.0"] * 24),
    "2022-08-15 9:42:24.776," + ",".join(["3.1"] * 22) + ",,-1",
    "not a time," + ",".join(["3.0"] * 24),
    "2022-08-15 9:42:24.786,1,2",
]
MOCAP = [
    "time,x,y,z,rotation,,,",
    "2022-08-15 9:42:24.700,0.5,1.5,0.97,0.0,1.0,0.0,0.0",
    "2022-08-15 9:42:24.800,0.5,1.5,0.97,0.0,0.0,0.0,0.0",
]


def write_lias(folder: Path, run: str = "mid") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"UWB_dynamic_exp_{run}.csv").write_text("\n".join(UWB) + "\n")
    (folder / f"motion_capture_dynamic_exp_{run}.csv").write_text("\n".join(MOCAP) + "\n")
    return folder


def test_lias_lines_become_these_records_and_bad_cells_are_counted(tmp_path: Path) -> None:
    report = import_lias("mid", write_lias(tmp_path / "data"), tmp_path / "out")
    log, _ = read_log(report.log_path)
    ranges = [r for r in log if isinstance(r, Range)]
    assert len([r for r in log if isinstance(r, Anchor)]) == 8
    assert {r.tag for r in log if isinstance(r, Body)} == {"T0", "T1", "T2"}
    assert len(ranges) == 24 + 22
    assert ranges[0] == Range(0.0, "A0", "T0", 3.0, 0.1)
    assert ranges[-1].t == pytest.approx(0.01) and (ranges[-1].a, ranges[-1].b) == ("A7", "T0")
    uwb = report.sources[0]
    assert uwb.by_reason["range cells empty or not a positive number"] == 1  # one line
    assert uwb.first_bad[0].reason == "range cells empty or not a positive number (columns 24, 25)"
    assert uwb.bad == 3  # a line's two cells, a time, a short line
    truth, _ = read_log(report.truth_path)
    # the body frame points down: a half turn about x is the upright frame at heading 0
    assert [t for t in truth if isinstance(t, Truth)] == [
        Truth(-0.066, "trolley", (0.5, 1.5, 0.97), 0.0, group="body")
    ]
    assert report.sources[1].by_reason["quaternion not a rotation"] == 1


def test_lias_upright_heading_turns_with_the_body() -> None:
    # a half turn about x, then a yaw of 30 deg about the world's z: q = q_z(30) q_x(180)
    half = math.radians(15.0)
    qw, qx, qy, qz = 0.0, math.cos(half), math.sin(half), 0.0
    assert upright_yaw(qw, qx, qy, qz) == pytest.approx(math.radians(30.0))


def test_lias_import_refuses_what_it_cannot_read(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown LIAS run"):
        import_lias("quick", tmp_path, tmp_path / "out")
    with pytest.raises(LogFormatError, match="no such file"):
        import_lias("fast", tmp_path, tmp_path / "out")


def _first(path: Path, kind: str, until_s: float) -> list[dict]:
    """The file's records of type `kind` up to time `until_s` (they are in time order)."""
    import gzip
    import json

    out = []
    with gzip.open(path, "rt") as stream:
        for line in stream:
            rec = json.loads(line)
            if rec["type"] == kind:
                if rec["t"] > until_s:
                    break
                out.append(rec)
    return out


@pytest.mark.parametrize("run", ["mid", "fast"])
def test_committed_lias_ranges_agree_with_their_truth_in_the_upright_frame(run: str) -> None:
    """The frame the importer chose: each range against the truth pose composed with the tag's
    offset, less its link's median, is within a few cm (the offsets taken in the down-pointing
    frame instead give about twice that)."""
    from fgloc.io.lias import ANCHORS, TAG_OFFSETS

    folder = Path(__file__).resolve().parents[1] / "datasets" / "lias" / run
    ranges = _first(folder / "log.jsonl.gz", "range", 15.0)
    track = _first(folder / "truth.jsonl.gz", "truth", 16.0)
    tt = np.array([t["t"] for t in track])
    xy = np.array([t["xyz"][:2] for t in track])
    yaw = np.unwrap([t["yaw"] for t in track])
    anchors = {f"A{j}": np.array(p[:2]) for j, p in enumerate(ANCHORS)}
    by_link: dict[tuple[str, str], list[float]] = {}
    for r in ranges:
        th = float(np.interp(r["t"], tt, yaw))
        p = np.array([np.interp(r["t"], tt, xy[:, 0]), np.interp(r["t"], tt, xy[:, 1])])
        ox, oy, _ = TAG_OFFSETS[int(r["b"][1:])]
        tag = p + np.array(
            [math.cos(th) * ox - math.sin(th) * oy, math.sin(th) * ox + math.cos(th) * oy]
        )
        by_link.setdefault((r["a"], r["b"]), []).append(
            r["range"] - float(np.linalg.norm(tag - anchors[r["a"]]))
        )
    spread = np.median([np.median(np.abs(np.array(v) - np.median(v))) for v in by_link.values()])
    assert spread < 0.055, spread  # measured 0.031 (mid), 0.045 (fast); y flipped 0.064, 0.128


def _track(records: list[Record], config: object = None) -> tuple[list, object]:
    from fgloc.core.records import record_time
    from fgloc.estimator.online import OnlineTracker

    tracker = OnlineTracker(config or load_config())  # type: ignore[arg-type]
    untimed = [r for r in records if record_time(r) is None]
    rounds: dict[int, list[Record]] = {}
    for r in records:
        if (t := record_time(r)) is not None:
            rounds.setdefault(int(t * 6.0), []).append(r)
    estimates = []
    for i, k in enumerate(sorted(rounds)):
        result = tracker.update((untimed if i == 0 else []) + rounds[k])
        estimates += [e for e in result.estimates if e.id == "trolley"]
    return estimates, tracker


def test_online_a_body_is_tracked_with_its_biases_round_by_round() -> None:
    records, truth = trolley(seed=3)
    estimates, tracker = _track(records)
    assert len(estimates) == 120  # one a round, from the first
    pos, yaw = _errors(estimates, truth)
    # measured 0.017 m (p90 0.057) and 1.4 deg at the median: causal, declared sigmas
    assert np.median(pos) < 0.03 and np.percentile(pos, 90) < 0.1
    assert np.median(yaw) < 3.0
    (status,) = [s for s in tracker.status() if s.node_id == "trolley"]  # type: ignore[attr-defined]
    assert status.state == "tracking"
    for name, bias in status.calibration["range_bias"]["links"].items():
        tag, anchor = name.split("-")
        assert bias == pytest.approx(ANCHOR_BIAS[anchor] + TAG_BIAS[tag], abs=0.05)
    counts = tracker.counts()  # type: ignore[attr-defined]
    assert counts["used: range (rigid body, online)"] == 20 * 20 * 18
    assert "unused: body records" not in counts


def test_online_a_body_silent_longer_than_the_window_starts_afresh_where_it_was() -> None:
    records, truth = trolley(seed=4)
    silent = [r for r in records if not (isinstance(r, Range) and 8.0 <= r.t < 14.0)]
    estimates, tracker = _track(silent)
    assert tracker.counts()["body graph started afresh after a silence"] == 1  # type: ignore[attr-defined]
    after = [e for e in estimates if e.t >= 14.0]
    pos, _ = _errors(after, truth)
    assert after and np.median(pos) < 0.03  # measured 0.010 (biases carried; 0.061 without)


def test_lias_lines_too_long_or_out_of_order_or_out_of_bounds_are_handled(tmp_path: Path) -> None:
    from fgloc.io.sources import MAX_LINE_BYTES

    folder = write_lias(tmp_path / "data")
    uwb = folder / "UWB_dynamic_exp_mid.csv"
    later = "2022-08-15 9:42:25.766," + ",".join(["3.0"] * 24)
    uwb.write_text(later + "\n" + "x" * (MAX_LINE_BYTES + 10) + "\n" + uwb.read_text())
    mocap = folder / "motion_capture_dynamic_exp_mid.csv"
    mocap.write_text(mocap.read_text() + "2022-08-15 9:42:24.900,1e300,1e300,0,1e300,0,0,0\n")
    report = import_lias("mid", folder, tmp_path / "out")
    assert report.sources[0].by_reason[f"line longer than {MAX_LINE_BYTES} bytes"] == 1
    assert report.sources[1].by_reason["motion capture position out of bounds"] == 1
    log, _ = read_log(report.log_path)
    times = [r.t for r in log if isinstance(r, Range)]
    assert min(times) == 0.0 and max(times) == pytest.approx(1.0)  # from the earliest line


def test_bad_body_input_is_counted_not_a_crash_nor_a_node_of_its_own() -> None:
    records, _ = trolley(seed=3, duration_s=2.0)
    ranges = [r for r in records if isinstance(r, Range)]
    extra: list[Record] = [
        Range(0.5, "A0", "T0", 0.0),  # no horizontal distance (the body is at the anchors' height)
        ranges[0],  # the same range twice
        Range(0.5, "A1", "trolley", 2.0),  # a range to the body itself
        Body("A2", "T9", (0.0, 0.0, 0.0)),  # an anchor's ID as a body
    ]
    from fgloc.core.records import Fix

    extra.append(Fix(0.5, "trolley", (50.0, 50.0, 1.0), 1.0))  # a fix of the body's ID
    counts: Counter[str] = Counter()
    rest, (result,) = smooth_bodies(records + extra, load_config(), counts)
    assert result.status.state == "tracking"
    assert counts["unused: range not longer than its anchor's height above the body"] == 1
    assert counts["unused: range repeated (same time, link and value)"] == 1
    assert counts["unused: range naming a body (its tags range, not the body)"] == 1
    assert counts["unused: body record naming an anchor as a body or a tag"] == 1
    assert counts["unused: fix of a body (it takes its tags' ranges)"] == 1
    assert not any(isinstance(r, Range | Fix) for r in rest)  # no node 'trolley' elsewhere


def test_tags_at_one_point_give_no_heading_and_a_covariance_that_holds_the_offset() -> None:
    records, _ = trolley(seed=3, duration_s=5.0)
    one: list[Record] = [
        r
        for r in records
        if not isinstance(r, Body | Range) or (isinstance(r, Range) and r.b == "T0")
    ]
    one.append(Body("trolley", "T0", (0.1, 0.0, 0.0), z=1.0))
    _, (result,) = smooth_bodies(one, load_config(), Counter())
    assert "heading" in result.status.checks
    assert all(e.yaw is None for e in result.estimates)
    assert all(e.cov is not None and e.cov[0][0] >= 0.01 for e in result.estimates)  # |o|^2


def test_a_long_gap_in_a_body_log_is_two_spans_not_a_run_of_empty_ones() -> None:
    from dataclasses import replace

    records, _ = trolley(seed=3, duration_s=4.0)
    later = [replace(r, t=r.t + 1e6) for r in records if isinstance(r, Range)]
    config = load_config(body={"chunk_s": 2.0})
    _, (result,) = smooth_bodies(records + later, config, Counter())
    assert result.status.calibration["spans"]["count"] == 4  # two of each 4 s, none between
    assert {round(e.t // 1e6) for e in result.estimates} == {0, 1}
