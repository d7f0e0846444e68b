"""Device protocols byte by byte, from the DWM1001 Firmware API guide's layouts: the shell's
`lec`/`lep`/`les` lines and the TLV answer to `dwm_loc_get`; resynchronizing after garbage
and partial frames; telling a wrong protocol; the mapping file; captures; the merge's cuts."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from fgloc.bench.fuzz_protocols import fuzz_protocol
from fgloc.core.records import Anchor, Fix, Range
from fgloc.io.live.capture import EVENT, RX, CaptureWriter, Frame, merged_frames, read_capture
from fgloc.io.live.mapping import MappingError, check_sources, load_mapping, mapping_from_json
from fgloc.io.live.protocols import FrameError, SourceContext, decoder_for, frame_parser
from fgloc.io.live.protocols.dwm_tlv import TlvDecoder
from fgloc.pipeline.merge import LiveStream, ReplayFrames
from tests.helpers import LIVE_MAPPING as MAPPING

LEC = (
    b"DIST,2,AN0,1000,22.56,-24.47,0.99,20.47,AN1,1005,0.00,0.00,0.00,16.21,"
    b"POS,8.51,-9.76,11.07,50\r\n"
)
LES = b"1000[22.56,-24.47,0.99]=20.47 1005[0.00,0.00,0.00]=16.21 le_us=2576 est[8.51,-9.76,11.07,50]\r\n"  # noqa: E501

# dwm_loc_get answer of a tag: status ok; position 1.000, -2.000, 0.500 m, qf 80; one anchor
# 0x1000 at 3.210 m (quality 100) whose position is 0, 0, 2.500 m (qf 100)
TLV = bytes.fromhex(
    "400100410de803000030f8fffff40100005049150100108a0c0000640000000000000000c409000064"
)


def _decoder(protocol: str):  # type: ignore[no-untyped-def]
    mapping = mapping_from_json(MAPPING)
    ctx = SourceContext("/dev/ttyACM0", mapping, mapping.source_device("/dev/ttyACM0"))
    return decoder_for(protocol, ctx)


def test_lec_line_becomes_anchor_ranges_and_the_tags_fix() -> None:
    dec = _decoder("dwm1001-shell")
    records = dec.feed(b"\r\ndwm> lec\r\n" + LEC, 100.0)
    assert records == [
        Anchor("beacon1", (22.56, -24.47, 0.99)),
        Range(100.0, "uav", "beacon1", 20.47),
        Range(100.0, "uav", "s1", 16.21, sigma=0.2),
        Fix(100.0, "uav", (8.51, -9.76, 11.07), 2.5),
    ]
    assert dec.counts["shell_lines"] == 1 and dec.counts["frames"] == 1
    again = dec.feed(LEC, 100.2)  # the anchor once per run
    assert [type(r).__name__ for r in again] == ["Range", "Range", "Fix"]


def test_les_and_lep_lines_and_a_lec_line_without_position() -> None:
    dec = _decoder("dwm1001-shell")
    les = dec.feed(LES, 1.0)
    assert [type(r).__name__ for r in les] == ["Anchor", "Range", "Range", "Fix"]
    assert dec.feed(b"POS,1.00,2.00,0.50,77\r\n", 2.0) == [Fix(2.0, "uav", (1.0, 2.0, 0.5), 2.5)]
    assert dec.feed(b"POS,1.00,2.00,0.50,0\r\n", 2.1) == []  # quality 0: no position
    no_pos = dec.feed(b"DIST,1,AN0,1005,0.00,0.00,0.00,3.00\r\n", 3.0)
    assert no_pos == [Range(3.0, "uav", "s1", 3.0, sigma=0.2)]


@pytest.mark.parametrize(
    "line",
    [
        b"DIST,3,AN0,1000,1,2,3,4",
        b"DIST,1,AN0,1000,1,2,3,-4",
        b"DIST,1,AN0,10G0,1,2,3,4",
        b"DIST,1,XX0,1000,1,2,3,4",
        b"DIST,1,AN0,1000,1,2,nan,4",
        b"DIST,1,AN0,1000,1,2,3,4,POS,1,2,3,101",
        b"DIST,x",
        b"POS,1,2",
        b"\xff\xfeDIST",
    ],
)
def test_a_malformed_shell_line_is_a_frame_error(line: bytes) -> None:
    with pytest.raises(FrameError):
        frame_parser("dwm1001-shell")(line)


def test_shell_resynchronizes_after_garbage_and_a_partial_line() -> None:
    dec = _decoder("dwm1001-shell")
    assert dec.feed(b"\x93\x11\xfe garbage\r\nDIST,2,AN0,10", 1.0) == []
    dec.reset()  # the link came back: the half line is dropped, not glued to the next one
    records = dec.feed(LEC, 2.0)
    assert len(records) == 4 and dec.counts["partial"] == 1
    assert dec.counts["bad_frames"] == 1  # the garbage line


def test_tlv_response_as_the_api_guide_lays_it_out() -> None:
    report = TlvDecoder.parse_frame(TLV)
    assert report is not None
    assert report.pos == (1.0, -2.0, 0.5) and report.pos_qf == 80
    (r,) = report.ranged
    assert (r.device, r.distance_m, r.qf, r.xyz) == ("1000", 3.21, 100, (0.0, 0.0, 2.5))
    dec = _decoder("dwm1001-tlv")
    assert dec.poll_bytes == b"\x0c\x00"
    records = dec.feed(TLV, 5.0)
    assert records == [
        Anchor("beacon1", (0.0, 0.0, 2.5)),
        Range(5.0, "uav", "beacon1", 3.21),
        Fix(5.0, "uav", (1.0, -2.0, 0.5), 2.5),
    ]


def test_tlv_skips_garbage_splits_and_repeats_and_drops_a_stale_partial() -> None:
    dec = _decoder("dwm1001-tlv")
    stream = b"\x00\x13\x40\x02" + TLV[:7]
    assert dec.feed(stream, 1.0) == []
    assert len(dec.feed(TLV[7:], 1.01)) == 3  # split across two reads
    assert dec.feed(TLV, 1.05) == []  # the same location read twice
    assert dec.counts["repeated"] == 1 and dec.counts["garbage_bytes"] == 4
    assert dec.feed(b"\x40\x01\x02", 1.1) == [] and dec.counts["device_errors"] == 1
    dec.feed(TLV[:10], 2.0)
    other = bytearray(TLV)
    other[5] ^= 1  # another position, so not a repeat
    assert len(dec.feed(bytes(other), 3.0)) == 2  # the stale half frame was dropped
    assert dec.counts["partial"] == 1


@pytest.mark.parametrize(
    "frame",
    [TLV[:-1], TLV[:19] + b"\x16" + TLV[20:], TLV[:18] + b"\x50" + TLV[19:], b"\x40\x02\x00"],
)
def test_a_broken_tlv_response_is_a_frame_error(frame: bytes) -> None:
    with pytest.raises(FrameError):
        TlvDecoder.parse_frame(frame)


def test_jsonl_lines_are_records_and_bad_lines_are_counted() -> None:
    dec = _decoder("jsonl")
    data = (
        b'{"type":"anchor","id":"b1","xyz":[0,0,1]}\n'
        b'{"type":"range","t":1.5,"a":"uav","b":"b1","range":3.2}\n'
        b"not json\n"
        b'{"type":"range","t":0.1,"a":"uav","b":"b1","range":3.2}\n'
    )
    records = dec.feed(data, 10.0)
    assert records == [Anchor("b1", (0.0, 0.0, 1.0)), Range(1.5, "uav", "b1", 3.2)]
    assert dec.counts["bad_frames"] == 2  # not JSON, and more than 1 s out of order


def test_a_device_speaking_another_protocol_is_named_within_a_second() -> None:
    dec = _decoder("dwm1001-shell")
    for i in range(12):  # TLV answers at 10 Hz into the shell decoder
        dec.feed(TLV, 1.0 + 0.1 * i)
    assert dec.problem is not None and "dwm1001-tlv" in dec.problem
    assert dec.feed(LEC, 3.0) == []  # not parsed as garbage forever: parsing stopped
    dec.reset()
    assert len(dec.feed(LEC, 4.0)) == 4 and dec.problem is None
    wrong_baud = _decoder("jsonl")
    for i in range(12):
        wrong_baud.feed(bytes((37 * i + k * 11) % 256 for k in range(64)), 1.0 + 0.1 * i)
    assert wrong_baud.problem is not None and "wrong baud rate" in wrong_baud.problem


def test_a_prompt_alone_is_not_a_wrong_protocol() -> None:
    dec = _decoder("dwm1001-shell")
    dec.feed(b"\r\ndwm> ", 1.0)
    dec.feed(b"lec\r\n", 2.5)
    assert dec.problem is None


def test_mapping_errors_come_before_anything_starts(tmp_path: Path) -> None:
    bad = dict(MAPPING, sources={"/dev/ttyACM0": "BEEF"})
    with pytest.raises(MappingError, match="BEEF"):
        mapping_from_json(bad)
    with pytest.raises(MappingError, match="given to devices"):
        mapping_from_json({"devices": {"1": "a", "2": "a"}})
    mapping = mapping_from_json(MAPPING)
    with pytest.raises(MappingError, match="not being read"):
        check_sources(mapping, ["/dev/ttyUSB1"], needs_device=False)
    with pytest.raises(MappingError, match="which device"):
        check_sources(mapping_from_json({"devices": {}}), ["/dev/ttyUSB1"], needs_device=True)
    path = tmp_path / "map.yaml"
    path.write_text("devices:\n  C0A1: {node: uav}\nsources:\n  /dev/ttyACM0: C0A1\n")
    assert load_mapping(path).source_device("/dev/ttyACM0").node == "uav"  # type: ignore[union-attr]
    path.write_text("devices: [unclosed\n")
    with pytest.raises(MappingError):
        load_mapping(path)


def test_capture_round_trip_and_a_killed_write_reads_to_the_last_whole_frame(
    tmp_path: Path,
) -> None:
    path = tmp_path / "capture.0.fgcap"
    writer = CaptureWriter(path, {"index": 0, "protocol": "jsonl"})
    frames = [Frame(1, 10.0, RX, b"abc"), Frame(3, 10.5, EVENT, b"{}"), Frame(4, 11.0, RX, b"")]
    for f in frames:
        writer.append(f)
    writer.close()
    cap = read_capture(path)
    assert cap.frames == frames and cap.header["protocol"] == "jsonl" and not cap.truncated
    with open(path, "ab") as stream:
        stream.write(struct.pack("<QdBI", 5, 12.0, RX, 100) + b"only part")
    cut = read_capture(path)
    assert cut.frames == frames and cut.truncated


def test_rounds_cut_on_idle_links_only_once_they_hold_a_range() -> None:
    anchor = b'{"type":"anchor","id":"b1","xyz":[0,0,1]}\n'
    fix = b'{"type":"fix","t":0.01,"id":"uav","xyz":[1,1,1],"sigma":2}\n'
    rng = b'{"type":"range","t":0.02,"a":"uav","b":"b1","range":3}\n'
    rng2 = b'{"type":"range","t":0.05,"a":"uav","b":"b1","range":3}\n'
    frames = [
        Frame(1, 100.000, RX, anchor),
        Frame(2, 100.050, RX, fix),  # quiet 50 ms, but nothing measured between nodes yet
        Frame(3, 100.100, RX, rng),
        Frame(4, 100.105, RX, rng2[:10]),  # 5 ms later: the same burst
        Frame(5, 100.130, RX, rng2[10:]),  # 25 ms later: the round above is closed
    ]
    stream = LiveStream(ReplayFrames(iter(frames)), [_decoder("jsonl")])
    rounds = list(stream.rounds(1 / 6))
    assert [[type(r).__name__ for r in rnd] for rnd in rounds] == [
        ["Anchor", "Fix", "Range"],
        ["Range"],
    ]
    assert stream.round_arrival == 100.130
    assert [f.seq for f in merged_frames([])] == []


@pytest.mark.parametrize("protocol", ["jsonl", "dwm1001-shell", "dwm1001-tlv"])
def test_fuzzed_frames_raise_only_the_typed_error(protocol: str) -> None:
    row = fuzz_protocol(protocol, 400, seed=1)
    assert row.untyped == [] and row.typed > 0 and row.parsed > 0


def test_several_log_files_merge_in_time_order(tmp_path: Path) -> None:
    from fgloc.io.logformat import write_log
    from fgloc.pipeline.merge import merge_logs

    write_log(tmp_path / "a.jsonl", [Range(0.0, "u", "b1", 1.0), Range(2.0, "u", "b1", 1.0)])
    write_log(tmp_path / "b.jsonl", [Anchor("b1", (0.0, 0.0, 0.0)), Range(1.0, "g", "b1", 2.0)])
    records, report = merge_logs([str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl")])
    out = list(records)
    assert [type(r).__name__ for r in out] == ["Anchor", "Range", "Range", "Range"]
    assert [getattr(r, "t", None) for r in out] == [None, 0.0, 1.0, 2.0]
    assert report.records == 4


class _Plots:
    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {}

    def scalar(self, path: str, value: float, t: float) -> None:
        self.values.setdefault(path, []).append(value)


def test_latency_and_link_counts_reach_the_viewer_and_the_status() -> None:
    import time

    from fgloc.core.records import Estimate
    from fgloc.core.results import RoundResult
    from fgloc.pipeline.live import _Latency

    stream = LiveStream(ReplayFrames(iter([])), [_decoder("jsonl")])
    plots = _Plots()
    latency = _Latency(stream, plots, clock=True)  # type: ignore[arg-type]
    stream.round_arrival = time.time() - 0.020  # the round's last byte came 20 ms ago
    latency(RoundResult(1.0, [Estimate(1.0, "uav", (0.0, 0.0, 0.0))]), None)
    (ms,) = plots.values["plots/latency_ms/live"]
    assert 20.0 <= ms < 1000.0
    assert plots.values["plots/links/0/reconnects"] == [0]
    doc = latency.document()
    assert doc["rounds"] == 1 and doc["p99"] >= 20.0


class _FakeConn:
    """A port that answers with `reply` and then fails as an unplugged device does."""

    def __init__(self, reply: bytes) -> None:
        self.reply, self.written, self.in_waiting = reply, bytearray(), 0

    def read(self, n: int) -> bytes:
        import time

        if self.reply:
            out, self.reply, self.since = self.reply, b"", time.monotonic()
            return out
        if b"lec" in self.written or time.monotonic() - self.since > 0.5:
            raise OSError("unplugged")
        time.sleep(0.01)  # a read that timed out
        return b""

    def write(self, data: bytes) -> None:
        self.written += data

    def close(self) -> None:
        return None


class _NoCapture:
    def append(self, frame: Frame) -> None:
        return None


@pytest.mark.parametrize(("reply", "sends_lec"), [(b"\r\ndwm> ", True), (LEC, False)])
def test_the_shell_stream_is_started_unless_it_is_already_running(
    reply: bytes, sends_lec: bool
) -> None:
    from fgloc.io.live.ports import Link, PortSpec, Sequencer

    conn = _FakeConn(reply)
    seq = Sequencer([_NoCapture()])  # type: ignore[list-item]
    link = Link(0, PortSpec("x", "x", 115200), conn, seq, b"\r\r", b"lec\r", (b"", 0.0))
    with pytest.raises(OSError):
        link._serve(conn)
    assert conn.written.startswith(b"\r\r") and (b"lec\r" in conn.written) == sends_lec
    assert [f.kind for f in seq.queue][:2] == [1, 0]  # the command sent, then the reply
