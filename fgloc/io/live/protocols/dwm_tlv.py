"""`dwm1001-tlv`: the DWM1001 UART TLV API (DWM1001 Firmware API guide), `dwm_loc_get`.

fgloc sends the request `0x0C 0x00` every `poll_period_s`; the module answers with TLV frames
(type, length, value; integers little-endian):

    0x40 0x01 err                      status (0: ok); an error ends the response here
    0x41 0x0D x y z qf                 the tag's position: int32 mm each, quality 0-100
    0x49 len cnt [addr d dqf x y z qf]*cnt   a tag: per anchor its uint16 UWB address,
                                       uint32 distance mm, its quality, its position (13 bytes)
    0x48 len cnt [addr d dqf]*cnt      an anchor node: per tag a 64-bit address, distance, quality

A response identical to the one before it is the module's latest location read twice (polled
faster than its update rate) and is counted `repeated`, not used again. Bytes that do not
start a response are skipped one at a time (`garbage_bytes`) until one does; a response not
complete within 0.5 s of its first byte is dropped (`partial`). Responses carry no time:
records get the arrival time of their last byte.
"""

from __future__ import annotations

import struct

from fgloc.core.records import Record
from fgloc.io.live.protocols.base import (
    MAX_DISTANCE_M,
    Decoder,
    DeviceReport,
    FrameError,
    Ranged,
    SourceContext,
    register,
)

LOC_GET = b"\x0c\x00"
T_STATUS, T_POS, T_AN_DIST, T_AN_POS_DIST = 0x40, 0x41, 0x48, 0x49
_POS = struct.Struct("<iiiB")
_TAG_ITEM = struct.Struct("<HIB")  # then a 13-byte position
_ANCHOR_ITEM = struct.Struct("<QIB")
PARTIAL_TIMEOUT_S = 0.5


def _position(value: bytes) -> tuple[tuple[float, float, float], int]:
    x, y, z, qf = _POS.unpack(value)
    if qf > 100:
        raise FrameError(f"position quality {qf} beyond 100")
    return (x / 1000.0, y / 1000.0, z / 1000.0), qf


def _distance(mm: int) -> float:
    d = mm / 1000.0
    if d > MAX_DISTANCE_M:
        raise FrameError(f"distance {d} m out of range")
    return d


def _ranged_tag(value: bytes) -> tuple[Ranged, ...]:
    cnt = value[0] if value else -1
    size = _TAG_ITEM.size + _POS.size
    if cnt < 0 or len(value) != 1 + size * cnt:
        raise FrameError(f"0x49 length {len(value)} does not fit {cnt} anchors")
    out = []
    for i in range(cnt):
        off = 1 + size * i
        addr, mm, dqf = _TAG_ITEM.unpack_from(value, off)
        xyz, _ = _position(value[off + _TAG_ITEM.size : off + size])
        out.append(Ranged(f"{addr:04X}", xyz, _distance(mm), min(dqf, 100)))
    return tuple(out)


def _ranged_anchor(value: bytes) -> tuple[Ranged, ...]:
    cnt = value[0] if value else -1
    if cnt < 0 or len(value) != 1 + _ANCHOR_ITEM.size * cnt:
        raise FrameError(f"0x48 length {len(value)} does not fit {cnt} tags")
    out = []
    for i in range(cnt):
        addr, mm, dqf = _ANCHOR_ITEM.unpack_from(value, 1 + _ANCHOR_ITEM.size * i)
        out.append(Ranged(f"{addr:016X}", None, _distance(mm), min(dqf, 100)))
    return tuple(out)


def response_length(buf: bytes | bytearray) -> int | None:
    """The length of the response at the start of `buf`: None while incomplete; FrameError
    if it is not a dwm_loc_get response."""
    if len(buf) < 3:
        return None
    if buf[0] != T_STATUS or buf[1] != 1:
        raise FrameError(f"a response starts 0x40 0x01, not 0x{buf[0]:02X} 0x{buf[1]:02X}")
    if buf[2] != 0:
        return 3
    if len(buf) < 5:
        return None
    if buf[3] != T_POS or buf[4] != _POS.size:
        raise FrameError("after the status a position (0x41 0x0D) must follow")
    end = 5 + _POS.size
    if len(buf) < end + 2:
        return None
    if buf[end] not in (T_AN_DIST, T_AN_POS_DIST):
        raise FrameError(f"distances are 0x48 or 0x49, not 0x{buf[end]:02X}")
    total = end + 2 + buf[end + 1]
    return total if len(buf) >= total else None


@register
class TlvDecoder(Decoder):
    name = "dwm1001-tlv"
    poll_bytes = LOC_GET
    poll_period_s = 0.05
    needs_device = True
    report_is_round = True

    def __init__(self, ctx: SourceContext) -> None:
        super().__init__(ctx)
        self.buf = bytearray()
        self.started_t = 0.0
        self.last: bytes | None = None

    @staticmethod
    def parse_frame(frame: bytes) -> DeviceReport | None:
        """One whole dwm_loc_get response: a report, None for an error status."""
        n = response_length(frame)
        if n is None or n != len(frame):
            raise FrameError(f"a response of {len(frame)} bytes is not whole")
        if frame[2] != 0:
            return None
        pos, qf = _position(frame[5:18])
        value = frame[20:]
        ranged = _ranged_tag(value) if frame[18] == T_AN_POS_DIST else _ranged_anchor(value)
        return DeviceReport(ranged, pos, qf)

    def _feed(self, data: bytes, t: float) -> list[Record]:
        if self.buf and t - self.started_t > PARTIAL_TIMEOUT_S:
            self.counts["partial"] += 1
            self.buf = bytearray()
        if not self.buf:
            self.started_t = t
        self.buf += data
        out: list[Record] = []
        while self.buf:
            try:
                n = response_length(self.buf)
            except FrameError:
                del self.buf[0]
                self.counts["garbage_bytes"] += 1
                self.started_t = t
                continue
            if n is None:
                break
            frame, self.buf = bytes(self.buf[:n]), self.buf[n:]
            self.started_t = t
            out += self._response(frame, t)
        return out

    def _response(self, frame: bytes, t: float) -> list[Record]:
        try:
            report = self.parse_frame(frame)
        except FrameError as err:
            self.frame_bad(err, len(frame))
            return []
        if report is None:
            self.counts["device_errors"] += 1
            return []
        self.frame_ok()
        if frame == self.last:
            self.counts["repeated"] += 1
            return []
        self.last = frame
        return self.records_of(report, t)

    def _drop_partial(self) -> bool:
        had = bool(self.buf)
        self.buf = bytearray()
        return had

    def _pending_bytes(self) -> int:
        return len(self.buf)

    @classmethod
    def looks_like(cls, data: bytes) -> bool:
        return b"\x40\x01\x00\x41\x0d" in data


def encode_response(report: DeviceReport, addresses: dict[str, int] | None = None) -> bytes:
    """The bytes a tag answers dwm_loc_get with (the emulator's side, and test fixtures)."""
    pos = report.pos or (0.0, 0.0, 0.0)
    out = bytearray(b"\x40\x01\x00\x41\x0d")
    out += _POS.pack(*(round(v * 1000) for v in pos), report.pos_qf if report.pos else 0)
    items = bytearray([len(report.ranged)])
    for r in report.ranged:
        xyz = r.xyz or (0.0, 0.0, 0.0)
        items += _TAG_ITEM.pack(int(r.device, 16), round(r.distance_m * 1000), r.qf)
        items += _POS.pack(*(round(v * 1000) for v in xyz), 100)
    out += bytes([T_AN_POS_DIST, len(items)]) + items
    return bytes(out)
