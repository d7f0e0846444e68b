"""`dwm1001-shell`: the Qorvo/Decawave DWM1001 PANS UART shell (DWM1001 Firmware API guide).

fgloc opens the shell with two carriage returns (the shell starts on two Enters within a
second), then sends `lec` (show distances in CSV), so a tag prints, at its update rate, lines

    DIST,<n>,AN0,<id>,<x>,<y>,<z>,<d>,AN1,...,POS,<x>,<y>,<z>,<qf>

with `n` ranged anchors, each its 16-bit UWB address in hex, its configured position and the
distance to it (m, two decimals), then the tag's own position and quality factor (0-100),
the POS part absent while the tag has no position. Also read: `lep` lines (`POS,x,y,z,qf`)
and `les` lines (`<id>[x,y,z]=<d> ... est[x,y,z,qf]`). The shell's prompt, echoed commands
and other output are counted `shell_lines` and skipped. Lines carry no time: every record
gets its line's arrival time (the host clock).
"""

from __future__ import annotations

import re

from fgloc.core.records import Record
from fgloc.io.live.protocols.base import (
    MAX_DISTANCE_M,
    DeviceReport,
    FrameError,
    Ranged,
    finite,
    register,
)
from fgloc.io.live.protocols.lines import LineDecoder

MAX_LINE = 2048
MAX_ANCHORS = 64
_HEX_ID = re.compile(r"[0-9A-Fa-f]{1,16}")
_LES_ITEM = re.compile(r"([0-9A-Fa-f]{1,16})\[([^\]]*)\]=(\S+)")
_LES_EST = re.compile(r"est\[([^\]]*)\]")


def _float(text: str, what: str, limit: float) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise FrameError(f"{what} is not a number ({text[:20]!r})") from err
    return finite(value, what, limit)


def _qf(text: str) -> int:
    if not text.strip().isdigit() or not 0 <= int(text) <= 100:
        raise FrameError(f"quality factor must be 0-100, got {text[:20]!r}")
    return int(text)


def _xyz(parts: list[str], what: str) -> tuple[float, float, float]:
    if len(parts) != 3:
        raise FrameError(f"{what} needs 3 coordinates")
    x, y, z = (_float(p, what, 1e7) for p in parts)
    return (x, y, z)


def _device(text: str) -> str:
    if not _HEX_ID.fullmatch(text):
        raise FrameError(f"device ID must be hex, got {text[:20]!r}")
    return text.upper()


def parse_lec(fields: list[str]) -> DeviceReport:
    """A `DIST,...` line, split at commas."""
    if len(fields) < 2 or not fields[1].isdigit():
        raise FrameError("DIST must be followed by the anchor count")
    n = int(fields[1])
    if n > MAX_ANCHORS:
        raise FrameError(f"{n} anchors in one line (at most {MAX_ANCHORS})")
    body, rest = fields[2 : 2 + 6 * n], fields[2 + 6 * n :]
    if len(body) != 6 * n:
        raise FrameError(f"DIST,{n} needs {6 * n} anchor fields, got {len(body)}")
    ranged = []
    for i in range(n):
        label, dev, x, y, z, d = body[6 * i : 6 * i + 6]
        if not label.startswith("AN"):
            raise FrameError(f"anchor {i} should start with AN, got {label[:20]!r}")
        ranged.append(
            Ranged(
                _device(dev),
                _xyz([x, y, z], "anchor position"),
                _nonneg(_float(d, "distance", MAX_DISTANCE_M)),
            )
        )
    pos, qf = None, 0
    if rest:
        if rest[0] != "POS" or len(rest) != 5:
            raise FrameError("after the anchors only POS,x,y,z,qf may follow")
        pos, qf = _xyz(rest[1:4], "position"), _qf(rest[4])
    return DeviceReport(tuple(ranged), pos, qf)


def _nonneg(d: float) -> float:
    if d < 0:
        raise FrameError(f"negative distance ({d})")
    return d


def parse_les(text: str) -> DeviceReport:
    """A `les` line: `<id>[x,y,z]=<d>` items, then `est[x,y,z,qf]` when there is a position."""
    ranged = [
        Ranged(
            _device(dev),
            _xyz(pos.split(","), "anchor position"),
            _nonneg(_float(d, "distance", MAX_DISTANCE_M)),
        )
        for dev, pos, d in _LES_ITEM.findall(text)
    ]
    est = _LES_EST.search(text)
    pos, qf = None, 0
    if est:
        parts = est.group(1).split(",")
        if len(parts) != 4:
            raise FrameError("est[] needs x,y,z,qf")
        pos, qf = _xyz(parts[:3], "position"), _qf(parts[3])
    if not ranged and pos is None:
        raise FrameError("a les line with neither distances nor est[]")
    return DeviceReport(tuple(ranged), pos, qf)


@register
class ShellDecoder(LineDecoder):
    name = "dwm1001-shell"
    start_bytes = b"\r\r"  # then, after the shell is up, `lec`
    needs_device = True
    report_is_round = True
    stream_command = b"lec\r"
    max_line = MAX_LINE

    @staticmethod
    def parse_frame(line: bytes) -> DeviceReport | None:
        """One shell line: a report, or None for a line that is not data (prompt, echo)."""
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError as err:
            raise FrameError(f"not ASCII at byte {err.start}") from err
        if text.startswith("dwm>"):
            text = text[4:].strip()
        if text.startswith("{"):
            raise FrameError("not shell output: a JSON object")
        if text.startswith("DIST,"):
            return parse_lec(text.split(","))
        if text.startswith("POS,"):
            parts = text.split(",")
            if len(parts) != 5:
                raise FrameError("POS needs x,y,z,qf")
            return DeviceReport((), _xyz(parts[1:4], "position"), _qf(parts[4]))
        if "]=" in text or text.startswith("est["):
            return parse_les(text)
        return None

    def _feed(self, data: bytes, t: float) -> list[Record]:
        out: list[Record] = []
        for line, report in self._parsed(data):
            if report is None:
                self.counts["shell_lines"] += bool(line.strip())
                if any(b < 9 or b > 126 for b in line.translate(None, b"\t")):
                    self.counts["garbage_bytes"] += len(line)
                continue
            self.frame_ok()
            out += self.records_of(report, t)
        return out

    @classmethod
    def looks_like(cls, data: bytes) -> bool:
        return b"DIST," in data or b"dwm>" in data or b"\nPOS," in data
