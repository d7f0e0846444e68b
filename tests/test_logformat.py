"""The log format: every record type round-trips, bad lines are skipped and counted with
their line numbers, strict mode raises, late records within 1 s are used; and the reader is
total: the faults once found in it (tracebacks, a whole log lost to one byte or one timestamp)
each have a regression test here."""

from __future__ import annotations

import gzip
import io
import json
import math
import zlib
from pathlib import Path
from typing import Any

import pytest

from fgloc.core.errors import LogFormatError, RecordError, SourceError
from fgloc.core.reasons import Skip
from fgloc.core.records import (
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
from fgloc.estimator.rounds import iter_rounds
from fgloc.io.logformat import (
    ReadReport,
    iter_records,
    parse_record,
    read_log,
    record_to_json,
    write_log,
    write_records,
)
from fgloc.io.sources import MAX_LINE_BYTES, FileSource, SerialSource, open_source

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
    Odometry(1.4, 1.4, "n1", (0.0, 0.0, 0.0), None, (0.05, 0.05, 0.2)),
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


_RANGE_PREFIX = '{"type": "range", "t": 1, "a": "u", "b": "n", "range": '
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
# each of these was a traceback, even with strict=True
ONCE_TRACEBACKS = [
    (_RANGE_PREFIX + "9" * 400 + "}", "too large"),  # OverflowError
    (_RANGE_PREFIX + "9" * 5000 + "}", "integer literal too long"),  # ValueError
    ("[" * 100_000, "nested too deep"),  # RecursionError
    ('{"type": "range", "t": 1e308, "a": "u", "b": "n", "range": 2.0}', "out of range"),
    ('{"type": "range", "t": 1, "a": "\\ud800", "b": "n", "range": 2.0}', "lone surrogate"),
    ('{"type": "odometry", "t0": 2, "t": 1, "id": "n", "delta": [0, 0, 0]}', "before 't0'"),
    ('{"type": "odometry", "t0": 1, "t": 2, "id": "n", "delta": [0, 0, 0], "sigma": [1, 0, 1]}',
     "> 0 in every axis"),
]  # fmt: skip
BAD_LINES += ONCE_TRACEBACKS


@pytest.mark.parametrize("line,reason", BAD_LINES)
def test_bad_line_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "anchor", "id": "b1", "xyz": [0, 0, 0]}'
    report = ReadReport()
    records = list(iter_records([good, line, "", good], report))
    assert len(records) == 2  # nothing already read is lost
    assert report.bad == 1
    assert report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason


@pytest.mark.parametrize("line,reason", BAD_LINES[:3] + ONCE_TRACEBACKS)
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


def test_a_missing_file_and_a_non_gzip_file_named_gz_are_format_errors(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError) as err:
        read_log(tmp_path / "missing.jsonl")
    assert "no such file" in str(err.value)
    bad_gz = tmp_path / "broken.jsonl.gz"
    bad_gz.write_bytes(b"this is not gzip")
    for strict in (False, True):  # was one bad line, then "no anchor and no fix records"
        with pytest.raises(LogFormatError, match=r"not a gzip file \(incorrect header check\)"):
            read_log(bad_gz, strict=strict)


def test_nan_survives_nowhere() -> None:
    rec = parse_record({"type": "range", "t": 1, "a": "u", "b": "n", "range": 2.5})
    assert not math.isnan(rec.range)


def _read_bytes(
    tmp_path: Path, data: bytes, name: str = "log.jsonl"
) -> tuple[list[Any], ReadReport]:
    path = tmp_path / name
    path.write_bytes(data)
    return read_log(path)


def _range_lines(times: list[float]) -> bytes:
    return b"".join(_range_line(t).encode() + b"\n" for t in times)


def test_a_bad_deflate_block_keeps_the_records_before_it(tmp_path: Path) -> None:
    packer = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    deflate = packer.compress(_range_lines([1.0, 1.1, 1.2])) + packer.flush(zlib.Z_FULL_FLUSH)
    header = b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff"
    data = header + deflate + b"\x07" + b"\0" * 16  # 0x07: a final block of the invalid type 3
    records, report = _read_bytes(tmp_path, data, "log.jsonl.gz")  # was zlib.error
    assert [r.t for r in records] == [1.0, 1.1, 1.2]
    assert report.bad == 1 and report.first_bad[0].line_no == 4
    assert report.first_bad[0].reason.startswith("gzip stream corrupt: ")
    assert "invalid block type" in report.first_bad[0].reason
    with pytest.raises(LogFormatError) as err:
        read_log(tmp_path / "log.jsonl.gz", strict=True)
    assert err.value.line_no == 4


@pytest.mark.parametrize("keep", [-8, -12, 40, 3])
def test_a_truncated_gzip_keeps_every_whole_line_before_the_cut(tmp_path: Path, keep: int) -> None:
    packed = gzip.compress(_range_lines([t / 10 for t in range(50)]))
    cut = packed[:keep]
    whole_lines = zlib.decompressobj(31).decompress(cut).count(b"\n")
    records, report = _read_bytes(tmp_path, cut, "log.jsonl.gz")  # was EOFError
    assert len(records) == whole_lines
    assert report.bad == 1 and report.first_bad[0].line_no == whole_lines + 1
    assert "truncated" in report.first_bad[0].reason


def test_a_wrong_checksum_costs_one_line_after_the_last(tmp_path: Path) -> None:
    packed = gzip.compress(_range_lines([1.0, 2.0]))
    records, report = _read_bytes(tmp_path, packed[:-8] + b"\0\0\0\0" + packed[-4:], "x.gz")
    assert len(records) == 2
    assert report.first_bad[0].line_no == 3 and "incorrect data check" in report.first_bad[0].reason


def test_gzip_is_found_by_its_first_bytes_and_two_members_are_read(tmp_path: Path) -> None:
    data = gzip.compress(_range_lines([1.0])) + gzip.compress(_range_lines([2.0]))
    records, report = _read_bytes(tmp_path, data, "misnamed.jsonl")
    assert [r.t for r in records] == [1.0, 2.0] and report.bad == 0


@pytest.mark.parametrize("gzipped", [False, True])
def test_one_non_utf8_byte_costs_its_own_line_only(tmp_path: Path, gzipped: bool) -> None:
    lines = _range_lines([1.0, 1.1, 1.2, 1.3]).split(b"\n")
    lines[2] = lines[2].replace(b'"u"', b'"\xffu"')
    data = b"\n".join(lines)
    name = "log.jsonl.gz" if gzipped else "log.jsonl"
    records, report = _read_bytes(tmp_path, gzip.compress(data) if gzipped else data, name)
    assert [r.t for r in records] == [1.0, 1.1, 1.3]  # was: the whole log, "line 0"
    assert report.bad == 1 and report.first_bad[0].line_no == 3
    assert report.first_bad[0].reason.startswith("not UTF-8 (byte 0xff")


def test_a_line_longer_than_the_bound_is_one_bad_line(tmp_path: Path) -> None:
    record = _range_line(1.5)
    at_bound = record[:-1] + " " * (MAX_LINE_BYTES - len(record)) + "}"
    data = _range_lines([1.0]) + at_bound.encode() + b"\n"
    data += b"[" + b"x" * (3 * MAX_LINE_BYTES) + b"\n" + _range_lines([2.0])
    records, report = _read_bytes(tmp_path, data)
    assert [r.t for r in records] == [1.0, 1.5, 2.0]
    assert report.bad == 1 and report.first_bad[0].line_no == 3
    assert "longer than" in report.first_bad[0].reason and report.lines == 4


def test_every_line_is_a_record_a_bad_line_or_blank(tmp_path: Path) -> None:
    data = _range_lines([1.0, 2.0]) + b"\n  \r\n" + b"junk\n\xfe\n" + _range_lines([3.0])
    records, report = _read_bytes(tmp_path, b"\xef\xbb\xbf" + data)  # a byte order mark first
    assert (len(records), report.bad, report.blank, report.lines) == (3, 2, 2, 7)


def _times(lines: list[str]) -> tuple[list[float | None], ReadReport]:
    report = ReadReport()
    return [getattr(r, "t", None) for r in iter_records(lines, report)], report


def test_one_record_from_the_future_does_not_rule_the_log() -> None:
    times, report = _times([_range_line(t) for t in (10, 10.1, 7210, 10.2, 10.3, 10.4, 10.5)])
    assert times == [10, 10.1, 10.2, 10.3, 10.4, 10.5]  # was: only 10, 10.1 and 7210
    assert report.bad == 1 and report.first_bad[0].line_no == 3
    assert report.first_bad[0].reason == "from the future: 7199.600 s ahead of the log's clock"
    assert report.by_reason == {Skip.FROM_FUTURE: 1}


def test_a_real_gap_is_confirmed_by_the_records_after_it() -> None:
    times, report = _times([_range_line(t) for t in (10, 10.1, 500, 499.5, 500.2)])
    assert times == [10, 10.1, 500, 499.5, 500.2] and report.bad == 0 and report.late_used == 1


def test_after_a_gap_the_old_clock_is_out_of_order() -> None:
    times, report = _times([_range_line(t) for t in (10, 500, 10.05, 500.1)])
    assert times == [10, 500, 500.1]
    assert report.first_bad[0].line_no == 3 and "out of order" in report.first_bad[0].reason


@pytest.mark.parametrize(
    "first,expected_bad", [(0.0, 0), (9_000.0, 1)], ids=["far past", "far future"]
)
def test_a_far_off_first_record_does_not_rule_the_log(first: float, expected_bad: int) -> None:
    later = [1.7e3 + k / 10 for k in range(5)]
    times, report = _times([_range_line(t) for t in [first, *later]])
    assert times[-5:] == later and report.bad == expected_bad
    assert len(times) == 6 - expected_bad


def test_held_records_come_out_in_file_order() -> None:
    anchor = '{"type": "anchor", "id": "b", "xyz": [0, 0, 0]}'
    lines = [_range_line(10), _range_line(7210), anchor, "junk", _range_line(10.2)]
    lines += [_range_line(10.3), _range_line(10.4)]
    times, report = _times(lines)
    assert times == [10, None, 10.2, 10.3, 10.4]
    assert [b.line_no for b in report.first_bad] == [2, 4]  # by line, though found in reverse


def test_a_jump_at_the_end_of_the_log_is_kept() -> None:
    times, report = _times([_range_line(10), _range_line(7210)])
    assert times == [10, 7210] and report.bad == 0


def test_strict_mode_raises_on_a_record_from_the_future() -> None:
    lines = [_range_line(t) for t in (10, 7210, 10.1, 10.2, 10.3)]
    with pytest.raises(LogFormatError) as err:
        list(iter_records(lines, ReadReport("x.jsonl"), strict=True))
    assert err.value.line_no == 2 and "from the future" in err.value.reason


def test_rounds_survive_huge_and_non_finite_times() -> None:
    records = [parse_record(json.loads(_range_line(t))) for t in (0.0, 0.1, 1e12)]
    records += [Range(t, "u", "n", 1.0) for t in (1e308, -1e308, math.inf, math.nan, 1.7e308)]
    rounds = list(iter_rounds(records, 1e-9))  # 1e21 empty rounds in the first gap alone
    assert [r for rnd in rounds for r in rnd] == records  # all of them, in arrival order
    assert [len(rnd) for rnd in rounds] == [1, 1, 1, 4, 1]  # late and non-finite ones join


def test_iter_records_takes_bytes_lines_and_file_lines(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    path.write_bytes(_range_lines([1.0, 2.0]))
    report = ReadReport()
    assert len(list(iter_records(FileSource(path).lines(), report, strict=True))) == 2
    report = ReadReport()
    assert len(list(iter_records([b'{"type":"anchor","id":"b","xyz":[0,0,0]}\r\n'], report))) == 1


def test_reasons_are_short_and_ascii_whatever_the_line_holds() -> None:
    report = ReadReport()
    list(iter_records(['{"type": "' + "\u00fc" * 10_000 + '"}'], report))
    reason = report.first_bad[0].reason
    assert reason.startswith("unknown type '\\xfc") and reason.isascii() and len(reason) < 80


class _FakePort:
    """A serial port that delivers `chunks`, then fails as an unplugged device does."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks, self.is_open, self.in_waiting = list(chunks), True, 0

    def __enter__(self) -> _FakePort:
        return self

    def __exit__(self, *args: object) -> None:
        self.is_open = False

    def read(self, size: int) -> bytes:
        import serial

        if not self.chunks:
            raise serial.SerialException("device reports readiness to read but returned no data")
        return self.chunks.pop(0)


def test_serial_lines_reach_the_reader_raw_and_a_failing_port_is_a_source_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import serial

    chunks = [b'{"type":"anchor","id":"b","xyz":[0,0,0]}\n{"type":"anchor",', b"", b'"id":"c",']
    chunks += [b'"xyz":[1,0,0]}\n\xff\xfe\n']
    monkeypatch.setattr(serial, "Serial", lambda *args, **kw: _FakePort(chunks))
    source = open_source("serial:///dev/ttyFAKE?baud=9600")
    report = ReadReport(source.name)
    records: list[Any] = []
    with pytest.raises(SourceError) as err:
        records.extend(iter_records(source.lines(), report))
    assert [r.id for r in records] == ["b", "c"]  # a line split across reads is one line
    assert report.first_bad[0].line_no == 3 and "not UTF-8" in report.first_bad[0].reason
    assert "failed while reading" in str(err.value) and err.value.exit_code == 4


def test_a_port_that_cannot_be_opened_is_a_source_error() -> None:
    with pytest.raises(SourceError) as err:
        list(SerialSource("/dev/no-such-port-fgloc", 115200).lines())
    assert "cannot open the port" in str(err.value)
    with pytest.raises(SourceError):
        open_source("serial:///dev/ttyUSB0?baud=fast")
