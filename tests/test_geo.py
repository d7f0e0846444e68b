"""WGS84 in and out (issue 26 item 5): geo records placed in the local ENU frame by the
reader, the origin's precedence, bad coordinates refused, estimates given back in WGS84 and
a log written in WGS84 tracked as its ENU twin."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from fgloc.core.config import load_config
from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Estimate, Fix, GeoAnchor, GeoFix, GeoOrigin, Record
from fgloc.io.geo import GeoFrame, GeoTracks, parse_origin
from fgloc.io.logformat import ReadReport, iter_records, write_log
from fgloc.pipeline.loop import read_records, run_online
from fgloc.sim.trackio import TrackioScenario, simulate_trackio

ORIGIN = (47.3769, 8.5417, 408.0)  # somewhere with a latitude far from 0


def geo_twin(records: list[Record], origin: tuple[float, float, float]) -> list[Record]:
    """The log with every fix and anchor in WGS84 about `origin` (a geo_origin first)."""
    out: list[Record] = [GeoOrigin(origin)]
    for rec in records:
        if isinstance(rec, Fix | Anchor):
            lat, lon, h = pymap3d.enu2geodetic(*rec.xyz, *origin)
            lla = (float(lat), float(lon), float(h))
            if isinstance(rec, Fix):
                out.append(GeoFix(rec.t, rec.id, lla, rec.sigma))
            else:
                out.append(GeoAnchor(rec.id, lla, rec.sigma))
        else:
            out.append(rec)
    return out


def _read(lines: list[str], origin: tuple[float, float, float] | None = None):
    report = ReadReport(geo=GeoFrame(origin))
    return list(iter_records(lines, report)), report


def test_enu_and_wgs84_round_trip_over_kilometres() -> None:
    frame = GeoFrame(ORIGIN)
    rng = np.random.default_rng(1)
    enu = rng.uniform(-5000, 5000, (50, 3)) * np.array([1, 1, 0.02])
    lla = frame.to_lla(enu)
    back = np.array([frame.to_enu(tuple(p)) for p in lla])
    np.testing.assert_allclose(back, enu, atol=1e-6)


def test_north_is_north_and_east_is_east() -> None:
    frame = GeoFrame(ORIGIN)
    e, n, u = frame.to_enu((ORIGIN[0] + 0.001, ORIGIN[1], ORIGIN[2]))
    assert n == pytest.approx(111.2, abs=0.2) and abs(e) < 1e-6 and abs(u) < 0.01
    e, n, u = frame.to_enu((ORIGIN[0], ORIGIN[1] + 0.001, ORIGIN[2]))
    assert e == pytest.approx(111.3 * np.cos(np.radians(ORIGIN[0])), abs=0.2) and abs(n) < 0.01


def test_the_reader_places_geo_records_about_the_logs_origin() -> None:
    lines = [
        json.dumps({"type": "geo_origin", "lla": list(ORIGIN)}),
        json.dumps({"type": "geo_anchor", "id": "b1", "lla": [ORIGIN[0], ORIGIN[1], 410.0]}),
        json.dumps(
            {
                "type": "geo_fix",
                "t": 1.0,
                "id": "uav",
                "lla": [47.3770, 8.5417, 420.0],
                "sigma": [2.0, 2.0, 4.0],
            }
        ),
    ]
    records, report = _read(lines)
    origin, anchor, fix = records
    assert isinstance(origin, GeoOrigin) and isinstance(anchor, Anchor) and isinstance(fix, Fix)
    np.testing.assert_allclose(anchor.xyz, (0.0, 0.0, 2.0), atol=1e-6)
    assert fix.xyz[1] == pytest.approx(11.12, abs=0.02) and fix.sigma == (2.0, 2.0, 4.0)
    assert fix.extra["lla"] == [47.3770, 8.5417, 420.0]
    assert report.geo.source == "the log's geo_origin record" and report.geo.converted == 2


def test_without_an_origin_the_first_geo_record_is_it_and_origin_wins() -> None:
    line = json.dumps(
        {"type": "geo_fix", "t": 0.0, "id": "u", "lla": [10.0, 20.0, 5.0], "sigma": 3.0}
    )
    (fix,), report = _read([line])
    np.testing.assert_allclose(fix.xyz, 0.0, atol=1e-9)
    assert report.geo.source == "the first geo record (u)"
    (fix,), report = _read([line], origin=(10.0, 20.0, 0.0))
    np.testing.assert_allclose(fix.xyz, (0.0, 0.0, 5.0), atol=1e-6)
    assert report.geo.source == "--origin"


@pytest.mark.parametrize("lla", [[91.0, 0.0, 0.0], [0.0, 181.0, 0.0], [0, 0, 2e5], [0, 0]])
def test_coordinates_that_are_not_wgs84_are_bad_lines(lla: list[float]) -> None:
    line = json.dumps({"type": "geo_fix", "t": 0.0, "id": "u", "lla": lla, "sigma": 3.0})
    records, report = _read([line])
    assert records == [] and report.bad == 1 and "lla" in report.first_bad[0].reason


@pytest.mark.parametrize("text", ["1,2", "a,b,c", "95,0,0", "0,0,nan"])
def test_a_bad_origin_is_a_config_error(text: str) -> None:
    with pytest.raises(ConfigError, match="--origin"):
        parse_origin(text)


def test_estimates_are_given_back_in_wgs84_and_as_tracks() -> None:
    frame = GeoFrame(ORIGIN)
    tracks = GeoTracks(frame)
    rows = [Estimate(float(t), "n1", (10.0 * t, 5.0, 1.0)) for t in range(3)]
    out = tracks.annotate(rows)
    for est in out:
        lat, lon, h = est.extra["lla"]
        np.testing.assert_allclose(frame.to_enu((lat, lon, h)), est.xyz, atol=1e-3)
    doc = json.loads(tracks.geojson())
    (feature,) = doc["features"]
    assert feature["geometry"]["type"] == "LineString"
    assert feature["geometry"]["coordinates"][0][:2] == pytest.approx(
        [out[0].extra["lla"][1], out[0].extra["lla"][0]]  # longitude first
    )
    assert doc["properties"]["origin_lla"] == list(ORIGIN)
    unplaced = GeoTracks(GeoFrame())
    assert unplaced.annotate(rows) == rows and unplaced.without_origin == 3


def test_a_log_in_wgs84_is_tracked_as_its_enu_twin(tmp_path: Path) -> None:
    records = simulate_trackio(TrackioScenario(seed=2, duration_s=5.0, ranging="fixed")).records
    enu_log, geo_log = tmp_path / "enu.jsonl", tmp_path / "geo.jsonl"
    write_log(enu_log, records)
    write_log(geo_log, geo_twin(records, ORIGIN))
    cfg = load_config(None)
    runs = []
    for path in (enu_log, geo_log):
        stream, report = read_records(str(path), limits=cfg.limits)
        summary = run_online(stream, cfg, report, keep_estimates=True)
        runs.append({(e.t, e.id): np.asarray(e.xyz) for e in summary.estimates})
    assert runs[0].keys() == runs[1].keys() and len(runs[0]) > 50
    worst = max(float(np.abs(runs[0][k] - runs[1][k]).max()) for k in runs[0])
    assert worst < 1e-4


def test_enu_records_beside_geo_ones_without_an_origin_are_warned_about() -> None:
    enu = json.dumps({"type": "anchor", "id": "a", "xyz": [1.0, 2.0, 0.0]})
    geo = json.dumps(
        {"type": "geo_fix", "t": 0.0, "id": "u", "lla": [10.0, 20.0, 5.0], "sigma": 3.0}
    )
    _, report = _read([enu, geo])
    (warning,) = report.geo.warnings
    assert "anchor records in ENU beside geo records" in warning
    _, report = _read([enu, geo], origin=(10.0, 20.0, 0.0))
    assert report.geo.warnings == []  # a declared origin is the ENU records' frame


def test_a_late_or_second_geo_origin_is_said_and_not_used() -> None:
    lines = [
        json.dumps(
            {"type": "geo_fix", "t": 0.0, "id": "u", "lla": [10.0, 20.0, 5.0], "sigma": 3.0}
        ),
        json.dumps({"type": "geo_origin", "lla": [10.0, 20.1, 0.0]}),
    ]
    _, report = _read(lines)
    assert report.geo.origin == (10.0, 20.0, 5.0)
    assert "is not used" in report.geo.warnings[0]


def test_a_geo_record_far_from_the_origin_breaks_the_enu_bands() -> None:
    far = json.dumps({"type": "geo_anchor", "id": "b", "lla": [-47.0, -172.0, 0.0]})
    records, report = _read([far], origin=ORIGIN)
    assert records == [] and report.bad == 1 and "anchor" in report.first_bad[0].reason
    exact = json.dumps({"type": "geo_anchor", "id": "c", "lla": list(ORIGIN), "sigma": 0})
    (anchor,), report = _read([exact])
    assert isinstance(anchor, Anchor) and anchor.sigma == 0


def test_geojson_keeps_every_nth_estimate_as_it_says(monkeypatch: pytest.MonkeyPatch) -> None:
    import fgloc.io.geo as geo

    monkeypatch.setattr(geo, "MAX_TRACK_POINTS", 10)
    tracks = GeoTracks(GeoFrame(ORIGIN))
    for k in range(100):
        tracks.annotate([Estimate(float(k), "n", (float(k), 0.0, 0.0))])
    (feature,) = json.loads(tracks.geojson())["features"]
    stride = feature["properties"]["every_nth_estimate"]
    kept = [
        round(GeoFrame(ORIGIN).to_enu((lat, lon, h))[0])
        for lon, lat, h in feature["geometry"]["coordinates"]
    ]
    assert stride == 16 and kept == list(range(0, 100, 16))


def test_geojson_points_are_in_time_order() -> None:
    tracks = GeoTracks(GeoFrame(ORIGIN))
    for t in (2.0, 0.0, 1.0):
        tracks.annotate([Estimate(t, "n", (t, 0.0, 0.0))])
    (feature,) = json.loads(tracks.geojson())["features"]
    props = feature["properties"]
    assert (props["t_first"], props["t_last"]) == (0.0, 2.0)
    east = [
        GeoFrame(ORIGIN).to_enu((lat, lon, h))[0]
        for lon, lat, h in feature["geometry"]["coordinates"]
    ]
    assert east == pytest.approx([0.0, 1.0, 2.0], abs=1e-4)  # lla rounded to 1e-9 degrees


def test_several_logs_share_one_frame(tmp_path: Path) -> None:
    from fgloc.pipeline.merge import merge_logs

    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text(json.dumps({"type": "geo_anchor", "id": "x", "lla": list(ORIGIN)}) + "\n")
    b.write_text(
        json.dumps(
            {"type": "geo_anchor", "id": "y", "lla": [ORIGIN[0] + 1e-4, ORIGIN[1], ORIGIN[2]]}
        )
        + "\n"
    )
    stream, report = merge_logs([str(a), str(b)])
    anchors = {r.id: r for r in stream}
    np.testing.assert_allclose(anchors["x"].xyz, 0.0, atol=1e-9)
    assert anchors["y"].xyz[1] == pytest.approx(11.1, abs=0.1)
    assert report.geo.converted == 2


def test_a_live_device_says_it_cannot_place_wgs84() -> None:
    from fgloc.io.live.protocols.base import FrameError
    from fgloc.io.live.protocols.jsonl import JsonlDecoder

    line = json.dumps({"type": "geo_fix", "t": 0, "id": "u", "lla": [1, 2, 3], "sigma": 1})
    with pytest.raises(FrameError, match="WGS84"):
        JsonlDecoder.parse_frame(line.encode())
