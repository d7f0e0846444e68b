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
