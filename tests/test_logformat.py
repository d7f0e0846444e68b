"""The log format: every record type round-trips, bad lines are skipped and counted with
their line numbers, strict mode raises, late records within 1 s are used."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest

from fgloc.errors import LogFormatError, RecordError
from fgloc.logformat import (
    ReadReport,
    iter_records,
    parse_record,
    read_log,
    record_to_json,
    write_log,
    write_records,
)
from fgloc.measurements import (
    Altitude,
    Anchor,
    Attitude,
    Candidate,
    Estimate,
    Fix,
    Measure,
    Odometry,
    Peer,
    Range,
    Tdoa,
    Truth,
    TwrOverheard,
)

ONE_OF_EACH = [
    Anchor("b1", (1.0, 2.0, 3.0), 0.02),
    Anchor("b2", (4.0, 5.0, 6.0)),
    Fix(0.5, "uav", (1.0, 2.0, 8.0), 2.5),
    Fix(0.6, "uav", (1.0, 2.0, 8.0), (2.0, 2.0, 4.0)),
    Altitude(0.7, "n1", 7.6, 0.3),
    Range(1.0, "uav", "n1", 12.5, 0.1, -81.5),
    Peer(1.1, "n1", "n2", 4.0, 0.3, -0.1, 0.1, 0.05, -77.0),
    Peer(1.2, "n1", "n2", 4.0),
    Attitude(1.3, "n1", 0.01, -0.02, 1.5, 0.01),
    Odometry(1.0, 1.4, "n1", (0.5, 0.0, 0.0), 0.1, 0.05, 0.01),
    Tdoa(1.5, "tag", "b1", "b2", 1.25, 0.1, -90.0),
    TwrOverheard(1.6, "tag", "b1", "b2", 1e-3, 2e-4, 1.1e-3, 3e-4, 5e-4, 6e-4, -88.0),
    Candidate("n1", "n2", 10.0, True, False),
    Measure("n1", "n2", {"reason": "spanning tree"}),
    Truth(1.7, "n1", (1.0, 1.0, 7.6), 0.3, "hop1-static"),
    Estimate(1.8, "n1", (1.0, 1.1, 7.6), ((1, 0, 0), (0, 1, 0), (0, 0, 1)), (0.1, 0.0, 0.0)),
]


def test_every_record_type_round_trips_in_memory() -> None:
    stream = io.StringIO()
    assert write_records(stream, ONE_OF_EACH) == len(ONE_OF_EACH)
    report = ReadReport()
    back = list(iter_records(io.StringIO(stream.getvalue()), report, strict=True))
    assert back == ONE_OF_EACH
    assert report.bad == 0


@pytest.mark.parametrize("suffix", [".jsonl", ".jsonl.gz"])
def test_files_round_trip_plain_and_gzip(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"log{suffix}"
    write_log(path, ONE_OF_EACH)
    records, report = read_log(path, strict=True)
    assert records == ONE_OF_EACH
    assert report.records == len(ONE_OF_EACH)


def test_unknown_fields_are_kept_for_the_round_trip() -> None:
    rec = parse_record({"type": "range", "t": 1, "a": "x", "b": "y", "range": 2, "snr": 13})
    assert rec.extra == {"snr": 13}
    assert record_to_json(rec)["snr"] == 13


BAD_LINES = [
    ("not json", "not valid JSON"),
    ('{"type": "range", "t": 1, "a": "u", "b": "n", "range": NaN}', "not finite"),
    ('{"type": "range", "t": 1, "a": "u", "b": "n", "range": Infinity}', "not finite"),
    ('{"type": "range", "t": 1, "a": "u", "b": "n", "range": -2.0}', "negative"),
    ('{"type": "range", "t": 1, "a": "u", "b": "u", "range": 2.0}', "same node"),
    ('{"type": "range", "t": 1, "a": "u", "range": 2.0}', "missing field 'b'"),
    ('{"type": "range", "t": 1, "a": "", "b": "n", "range": 2.0}', "non-empty"),
    ('{"type": "fix", "t": 1, "id": "u", "xyz": [1, 2], "sigma": 1}', "3 numbers"),
    ('{"type": "fix", "t": 1, "id": "u", "xyz": [1, 2, 3], "sigma": 0}', "> 0"),
    ('{"type": "warp_drive", "t": 1}', "unknown type"),
    ('{"t": 1}', "missing 'type'"),
    ("[1, 2, 3]", "not a JSON object"),
]


@pytest.mark.parametrize("line,reason", BAD_LINES)
def test_bad_line_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "anchor", "id": "b1", "xyz": [0, 0, 0]}'
    report = ReadReport()
    records = list(iter_records([good, line, "", good], report))
    assert len(records) == 2  # nothing already read is lost
    assert report.bad == 1
    assert report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason


@pytest.mark.parametrize("line,reason", BAD_LINES[:3])
def test_strict_mode_turns_the_first_bad_line_into_an_error(line: str, reason: str) -> None:
    with pytest.raises(LogFormatError) as err:
        list(
            iter_records(
                ['{"type": "anchor", "id": "b", "xyz": [0, 0, 0]}', line],
                ReadReport("x.jsonl"),
                strict=True,
            )
        )
    assert err.value.line_no == 2
    assert err.value.exit_code == 2
    assert "x.jsonl:2" in str(err.value)


def _range_line(t: float) -> str:
    return json.dumps({"type": "range", "t": t, "a": "u", "b": "n", "range": 3.0})


def test_records_up_to_one_second_late_are_used_and_later_ones_counted() -> None:
    lines = [_range_line(t) for t in (10.0, 10.5, 9.6, 11.0, 9.9, 12.0)]
    report = ReadReport()
    records = list(iter_records(lines, report))
    assert [r.t for r in records] == [10.0, 10.5, 9.6, 11.0, 12.0]
    assert report.late_used == 1
    assert report.bad == 1 and "out of order" in report.first_bad[0].reason
    assert report.first_bad[0].line_no == 5


def test_summary_names_counts_and_first_lines() -> None:
    report = ReadReport("log.jsonl")
    list(iter_records(["junk", "junk", _range_line(1.0)], report))
    text = report.summary()
    assert "2 bad lines" in text and "line 1:" in text and "line 2:" in text


def test_parse_record_rejects_booleans_as_numbers() -> None:
    with pytest.raises(RecordError):
        parse_record({"type": "altitude", "t": 1, "id": "n", "z": True})


def test_unreadable_file_is_a_format_error(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError):
        read_log(tmp_path / "missing.jsonl")
    bad_gz = tmp_path / "broken.jsonl.gz"
    bad_gz.write_bytes(b"this is not gzip")
    with pytest.raises(LogFormatError):
        read_log(bad_gz)


def test_nan_survives_nowhere() -> None:
    rec = parse_record({"type": "range", "t": 1, "a": "u", "b": "n", "range": 2.5})
    assert not math.isnan(rec.range)
