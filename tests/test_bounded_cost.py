"""Bounded cost for any accepted value (issue 22): a time of 1e12 s, a gap of 1e9 s, a range
near 1e4 m or coordinates near 1e5 m size no grid, no list of records and no loop over the
seconds or metres between them; the live decoders apply the reader's plausibility bands."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from fgloc.bench.fuzz_extreme import (
    MAX_MEMORY_RATIO,
    TIME_JUMPS,
    base_log,
    with_time_jump,
)
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.limits import Limits
from fgloc.core.reasons import implausible
from fgloc.core.records import Anchor, CameraTrack, Estimate, Range
from fgloc.estimator.rounds import iter_rounds
from fgloc.io.live.mapping import mapping_from_json
from fgloc.io.live.protocols import SourceContext, decoder_for
from fgloc.systems.locate3d import virtual
from fgloc.systems.locate3d.virtual import RegistrationParams, register_tracks
from fgloc.systems.pnploc.plan import locate_from_ranges
from fgloc.systems.trackio.floors import (
    HEIGHT_GAP_S,
    Building,
    FloorReport,
    NodeFloor,
    data_spans,
    heights_from,
)
from fgloc.systems.trackio.sweepfit import MAX_KNOTS, SweepRanges, fit_height
from tests.helpers import LIVE_MAPPING as MAPPING
from tests.helpers import hover_sweep_ranges

# ---------------------------------------------------------------------------------------------
# floors: heights only where the log has records


def _report(spans: tuple[tuple[float, float], ...]) -> FloorReport:
    node = NodeFloor("n1", 1, 0.99, 7.6, 0.4)
    return FloorReport((0.0, 30.0), (2.0, 20.0), {"n1": node}, Building((0.0, 5.0)), "uav", spans)


def test_heights_over_a_log_without_gaps_are_todays_one_a_second() -> None:
    records = [Range(float(t), "n1", "uav", 5.0) for t in np.arange(0.0, 100.0, 0.2)]
    config = EstimatorConfig()
    heights = heights_from(_report(data_spans(records, HEIGHT_GAP_S)), 30.37, 99.8, config)
    assert [h.t for h in heights] == [float(t) for t in np.arange(30.37, 99.8, 1.0)]
    assert heights == heights_from(_report(()), 30.37, 99.8, config)  # no times: the span


def test_a_last_line_at_1e12_costs_no_heights_for_the_seconds_before_it() -> None:
    """At c07515a `fgloc floors` tried to make 1e12 altitude records."""
    records = [Range(float(t), "n1", "uav", 5.0) for t in np.arange(0.0, 100.0, 0.2)]
    records.append(Range(1e12, "n1", "uav", 5.0))
    spans = data_spans(records, HEIGHT_GAP_S)
    assert spans == ((0.0, records[-2].t), (1e12, 1e12))
    heights = heights_from(_report(spans), 30.0, 1e12, EstimatorConfig())
    before, after = [h.t for h in heights if h.t < 200.0], [h.t for h in heights if h.t > 200.0]
    assert before == [float(t) for t in np.arange(30.0, 99.8 + HEIGHT_GAP_S + 1.0, 1.0)]
    assert len(before) + len(after) == len(heights) and 0 < len(after) <= HEIGHT_GAP_S + 1
    assert all(1e12 - HEIGHT_GAP_S <= t < 1e12 for t in after)


def test_heights_over_a_day_with_no_record_times_are_a_typed_error() -> None:
    with pytest.raises(ConfigError, match=r"no record\s+times"):
        heights_from(_report(()), 0.0, 1e12, EstimatorConfig())


# ---------------------------------------------------------------------------------------------
# sweep fit: a walker's knots


def test_a_walkers_fit_over_a_sweep_of_1e12_s_is_refused_not_1e12_knots() -> None:
    data = hover_sweep_ranges(6.0, 9.0, walk_mps=0.5)
    assert fit_height(data, 8.0, 0.01) is not None  # today's sweep: the walker fits
    t = data.t_s.copy()
    t[-1] = 1e12
    far = SweepRanges(t, data.world_c, data.range_m, data.sigma_m)
    start = time.perf_counter()
    assert fit_height(far, 8.0, 0.01) is None
    static = fit_height(far, 8.0, None)  # one height standing still: no knots at all
    assert static is not None and abs(static.z_m - 9.0) < 1.5
    assert time.perf_counter() - start < 30.0  # generous: milliseconds
    assert (data.t_s[-1] - data.t_s[0]) / 0.5 < MAX_KNOTS / 10  # today's sweeps: far below


# ---------------------------------------------------------------------------------------------
# virtual anchors: the grid over the camera tracks' times


def _walk(t: np.ndarray) -> np.ndarray:
    return np.column_stack([3.0 * np.sin(t / 7.0) + 0.1 * t, 2.0 * np.cos(t / 5.0)])


def _tracks(t: np.ndarray, camera: str = "cam1", track: str = "7") -> list[CameraTrack]:
    xy = _walk(t)
    return [
        CameraTrack(float(ti), camera, track, (float(x), float(y), 1.7), 0.1)
        for ti, (x, y) in zip(t, xy, strict=True)
    ]


def _nodes(t: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(4)
    xy = _walk(t) + rng.normal(0.0, 0.3, (len(t), 2))
    return {"n1": (t, np.column_stack([xy, np.full(len(t), 1.7)]))}


def test_the_grid_holds_only_the_times_a_track_is_seen() -> None:
    t = np.arange(0.0, 60.0, 0.5)
    today = np.arange(0.0, 60.0, 1.0)
    assert np.array_equal(virtual._grid([t], 1.0, 2.0), today)
    far = virtual._grid([np.r_[t, 1e12], np.array([5.25, 6.0, 7.75])], 1.0, 2.0)
    assert len(far) <= len(today) + 3 and far[-1] == 1e12
    assert set(today) <= set(far)


def test_a_camera_record_at_1e12_leaves_the_registration_as_it_was() -> None:
    t = np.arange(0.0, 60.0, 0.2)
    tracks, nodes = _tracks(t), _nodes(t)
    params = RegistrationParams()
    before = register_tracks(tracks, nodes, params)
    assert [r.node for r in before] == ["n1"]
    start = time.perf_counter()
    after = register_tracks([*tracks, *_tracks(np.array([1e12]))], nodes, params)
    assert after == before
    assert time.perf_counter() - start < 30.0  # generous: at c07515a, a 1e12-point grid


# ---------------------------------------------------------------------------------------------
# rounds, the viewer's regrouping, the plan's grid


def test_a_gap_of_1e9_s_is_one_step_of_the_rounds_not_1e10_empty_ones() -> None:
    records = [Range(t, "n1", "a1", 5.0) for t in (0.0, 0.05, 0.1, 1e9, 1e9 + 0.1, 1e12)]
    rounds = list(iter_rounds(records, 0.1))
    assert [[r.t for r in rnd] for rnd in rounds] == [
        [0.0, 0.05],
        [0.1],
        [1e9],
        [1e9 + 0.1],
        [1e12],
    ]


def test_the_viewers_rounds_of_a_smoothed_run_skip_a_long_gap() -> None:
    from fgloc.pipeline.loop import _rounds_of

    ests = [Estimate(t, "n1", (0.0, 0.0, 0.0)) for t in (0.0, 0.3, 1e9, 1e12)]
    assert [len(r.estimates) for r in _rounds_of(ests, 0.1)] == [1, 1, 1, 1]


def _today_locate(ranges: dict[str, float], anchors: dict, z_m: float) -> np.ndarray:
    """c07515a's grid search alone: 1 m cells over the anchors' box widened by the range."""
    world_a = np.array([anchors[k] for k in ranges], dtype=float)
    r = np.array(list(ranges.values()))
    dz2 = np.square(world_a[:, 2] - z_m)
    lo, hi = world_a[:, :2].min(axis=0) - r.max(), world_a[:, :2].max(axis=0) + r.max()
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1.0), np.arange(lo[1], hi[1] + 1.0))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    sq = np.square(grid[:, None, :] - world_a[None, :, :2]).sum(axis=2)
    return grid[int(np.argmin(np.square(np.sqrt(sq + dz2) - r).sum(axis=1)))]


def test_the_plans_spot_search_is_todays_indoors_and_bounded_for_1e5_m_anchors() -> None:
    anchors = {"a": (0.0, 0.0, 2.5), "b": (30.0, 0.0, 2.5), "c": (0.0, 20.0, 2.5)}
    truth = np.array([12.3, 7.7, 1.0])
    ranges = {k: float(np.linalg.norm(np.subtract(v, truth))) + 0.1 for k, v in anchors.items()}
    spot = locate_from_ranges(ranges, anchors, 1.0)
    assert spot is not None and np.hypot(spot[0] - 12.3, spot[1] - 7.7) < 0.5
    assert np.hypot(*(np.subtract(spot[:2], _today_locate(ranges, anchors, 1.0)))) < 1.0
    far = {"a": (-9e4, -9e4, 2.5), "b": (9e4, -9e4, 2.5), "c": (0.0, 9e4, 2.5)}
    start = time.perf_counter()  # at c07515a: a grid of 1.8e5 x 1.8e5 cells (about 500 GB)
    assert locate_from_ranges({"a": 9999.0, "b": 9999.0, "c": 9999.0}, far, 1.0) is not None
    assert time.perf_counter() - start < 60.0  # generous: a second


# ---------------------------------------------------------------------------------------------
# the whole track path: one extreme but accepted value, memory against the clean run

_CHILD = (
    "import json, sys\n"
    "from fgloc.bench.fuzz_extreme import base_log, run_track, with_time_jump, with_value\n"
    "lines = list(base_log('trackio'))\n"
    "kind = sys.argv[1]\n"
    "if kind in ('from', 'there', 'line', 'last'):\n"
    "    value = None if sys.argv[2] == 'edge' else float(sys.argv[2])\n"
    "    _, lines = with_time_jump(lines, kind, value)\n"
    "elif kind == 'range':\n"  # a range of w1 while it enters, in band
    "    i = next(i for i, l in enumerate(lines)\n"
    '             if b\'"a":"uav","b":"w1"\' in l and json.loads(l)["t"] > 1.5)\n'
    "    lines[i] = with_value(lines[i], ('range',), 9999.0)\n"
    "elif kind == 'anchor':\n"  # an anchor far out, in band
    '    i = next(i for i, l in enumerate(lines) if b\'"type":"anchor"\' in l)\n'
    "    lines[i] = with_value(lines[i], ('xyz', 0), 99999.0)\n"
    "o = run_track(list(lines), batch=False)\n"
    "assert o.untyped is None, o.untyped\n"
    "assert o.invalid_json == 0\n"
    "print(o.max_rss_kb, o.seconds)\n"
)


def _child(*args: str) -> tuple[int, float]:
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, check=True
    )
    rss, seconds = done.stdout.split()[-2:]
    return int(rss), float(seconds)


@pytest.fixture(scope="module")
def clean_run() -> tuple[int, float]:
    return _child("clean")


@pytest.mark.parametrize(
    "args",
    [
        ("from", "1e9"),  # a jump of 1e9 s that stays
        ("there", "edge"),  # 20 lines at 1e12 s, then back
        ("last", "1e12"),  # the last line at 1e12 s
        ("range", ""),
        ("anchor", ""),
    ],
)
def test_one_extreme_accepted_value_costs_what_the_clean_log_costs(
    args: tuple[str, str], clean_run: tuple[int, float]
) -> None:
    rss, seconds = _child(*args)
    assert rss <= MAX_MEMORY_RATIO * clean_run[0]
    assert seconds < 60.0 + 10 * clean_run[1]  # generous: about as long as the clean log


def test_the_time_jumps_move_only_times_and_stay_in_the_band() -> None:
    lines = base_log("trackio")
    for where, value in TIME_JUMPS:
        i, data = with_time_jump(lines, where, value)
        assert len(data) == len(lines) and data[:i] == lines[:i]
        for old, new in zip(lines, data, strict=True):
            a, b = json.loads(old), json.loads(new)
            assert {k: v for k, v in a.items() if k not in ("t", "t0")} == {
                k: v for k, v in b.items() if k not in ("t", "t0")
            }
            assert abs(b.get("t", 0.0)) <= 1e12
    _, jump = with_time_jump(lines, "there", None)
    times = [json.loads(line).get("t") for line in jump]
    assert max(t for t in times if t is not None) == pytest.approx(1e12 - 1.0)


# ---------------------------------------------------------------------------------------------
# live decoders: the reader's bands on the records they build


def _decoder(protocol: str, limits: Limits | None = None):  # type: ignore[no-untyped-def]
    mapping = mapping_from_json(MAPPING)
    ctx = SourceContext("/dev/ttyACM0", mapping, mapping.source_device("/dev/ttyACM0"))
    if limits is not None:
        ctx.limits = limits
    return decoder_for(protocol, ctx)


def test_a_shell_distance_and_anchor_beyond_the_bands_are_skipped_and_counted() -> None:
    dec = _decoder("dwm1001-shell")
    line = b"DIST,2,AN0,1000,2e5,0.00,0.99,20.47,AN1,1005,0.00,0.00,0.00,50000.00,POS,1,2,3,50\r\n"
    records = dec.feed(line, 1.0)
    assert [type(r).__name__ for r in records] == ["Range", "Fix"]
    assert dec.counts["bad_frames"] == 2
    reasons = sorted(k for k in dec.counts if k.startswith("bad: implausible"))
    assert len(reasons) == 2  # counted by reason, as the reader counts a bad line
    assert reasons[0].startswith(f"bad: {implausible('anchor', 'xyz', 'max_coord_m')}")
    assert reasons[1].startswith(f"bad: {implausible('range', 'range', 'max_range_m')}")
    again = dec.feed(b"DIST,1,AN0,1000,1.00,0.00,0.99,20.47\r\n", 2.0)
    assert [type(r).__name__ for r in again] == ["Anchor", "Range"]  # not taken as seen


def _tlv(distance_mm: int, x_mm: int) -> bytes:
    """`dwm_loc_get`'s answer: the tag at (x, -2, 0.5) m, qf 80; anchor 0x1000 at the
    distance, quality 100, at (0, 0, 2.5) m."""
    pos = struct.pack("<iiiB", x_mm, -2000, 500, 80)
    anchor = struct.pack("<HIB", 0x1000, distance_mm, 100) + struct.pack("<iiiB", 0, 0, 2500, 100)
    return b"\x40\x01\x00" + b"\x41\x0d" + pos + b"\x49\x15\x01" + anchor


def test_a_tlv_distance_and_position_beyond_the_bands_are_skipped_and_counted() -> None:
    dec = _decoder("dwm1001-tlv")
    assert len(dec.feed(_tlv(3210, 1000), 5.0)) == 3  # anchor, range, fix
    records = dec.feed(_tlv(50_000_000, 2_000_000_000), 6.0)  # 50 km; 2,000 km east
    assert records == [] and dec.counts["bad_frames"] == 2


def test_a_jsonl_record_beyond_the_sources_limits_is_a_bad_frame() -> None:
    dec = _decoder("jsonl", Limits(max_range_m=100.0))
    line = b'{"type":"range","t":1,"a":"u","b":"a1","range":500}\n'
    ok = b'{"type":"range","t":1.1,"a":"u","b":"a1","range":50}\n'
    assert dec.feed(line + ok, 1.0) == [Range(1.1, "u", "a1", 50.0)]
    assert dec.counts["bad_frames"] == 1 and dec.counts["frames"] == 1


def test_an_anchor_is_checked_once_it_is_built() -> None:
    dec = _decoder("dwm1001-shell", Limits(max_coord_m=10.0))
    records = dec.feed(b"DIST,1,AN0,1000,22.56,0.00,0.99,20.47\r\n", 1.0)
    assert records == [Range(1.0, "uav", "beacon1", 20.47)]
    assert not any(isinstance(r, Anchor) for r in records)
