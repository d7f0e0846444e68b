"""`track` and `smooth` with `--origin` and `--wgs84`: estimates in WGS84 beside ENU,
DIR/tracks.geojson, the frame in status.json, bad options refused. Integration: `track`
starts processes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fgloc.io.logformat import write_log
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from tests.helpers import one_line_error, run_main
from tests.test_geo import ORIGIN, geo_twin


@pytest.fixture(scope="module")
def geo_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("geo") / "log.jsonl"
    records = simulate_trackio(TrackioScenario(seed=1, duration_s=4.0, ranging="fixed")).records
    write_log(path, geo_twin(records, ORIGIN))
    return path


@pytest.mark.parametrize("command", ["track", "smooth"])
def test_wgs84_out_beside_enu(
    command: str,
    geo_log: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "run"
    argv = [command, str(geo_log), "--out", str(out), "--wgs84"]
    argv += ["--no-progress"] if command == "smooth" else []
    assert run_main(argv, monkeypatch) == 0
    said = capsys.readouterr().out
    assert "from the log's geo_origin record" in said and "tracks.geojson" in said
    first = json.loads((out / "estimates.jsonl").read_text().splitlines()[0])
    assert len(first["lla"]) == 3 and 47.3 < first["lla"][0] < 47.5
    tracks = json.loads((out / "tracks.geojson").read_text())
    assert tracks["type"] == "FeatureCollection" and tracks["features"]
    status = json.loads((out / "status.json").read_text())
    assert status["frame"]["origin_lla"] == list(ORIGIN)
    assert status["wgs84"]["tracks"] == "tracks.geojson"
    assert run_main(argv, monkeypatch) == 0  # its own earlier files are replaced


def test_bad_origin_and_live_sources_are_refused(
    geo_log: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = str(tmp_path / "o")
    assert run_main(["track", str(geo_log), "--out", out, "--origin", "95,0,0"], monkeypatch) == 2
    one_line_error(capsys, "--origin")
    two = ["track", str(geo_log), str(geo_log), "--out", out, "--wgs84"]
    assert run_main(two, monkeypatch) == 2
    one_line_error(capsys, "--wgs84")


def test_a_users_tracks_geojson_is_never_replaced(
    geo_log: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "tracks.geojson").write_text("my map\n")
    assert run_main(["track", str(geo_log), "--out", str(out), "--wgs84"], monkeypatch) == 2
    one_line_error(capsys, "tracks.geojson")
    assert (out / "tracks.geojson").read_text() == "my map\n"
    assert run_main(["track", str(geo_log), "--out", str(out)], monkeypatch) == 0  # no --wgs84
    assert (out / "tracks.geojson").read_text() == "my map\n"


def test_wgs84_without_an_origin_writes_no_tracks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "enu.jsonl"
    write_log(log, simulate_trackio(TrackioScenario(seed=1, duration_s=3.0)).records)
    out = tmp_path / "run"
    assert run_main(["track", str(log), "--out", str(out), "--wgs84"], monkeypatch) == 0
    assert "no WGS84 written" in capsys.readouterr().out
    assert not (out / "tracks.geojson").exists()
    status = json.loads((out / "status.json").read_text())
    assert status["wgs84"]["tracks"] is None and status["wgs84"]["estimates_before_an_origin"]
