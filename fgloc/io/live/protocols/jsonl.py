"""`jsonl`: the log format itself over the link, one record a line (`log-format.md`).

The device (or a gateway) timestamps its records: `t` is kept as sent. A line that is not a
record (or one outside the plausibility bands of the context's `limits`) is counted by
reason, as the log reader does; records more than 1 s behind the
source's newest time are counted `out of order` and not used.
"""

from __future__ import annotations

import json

from fgloc.core.errors import RecordError
from fgloc.core.records import GeoAnchor, GeoFix, GeoOrigin, Record, record_time
from fgloc.io.live.protocols.base import FrameError, SourceContext, register
from fgloc.io.live.protocols.lines import LineDecoder
from fgloc.io.logformat import MAX_LATE_S, parse_record

MAX_LINE = 1 << 16


@register
class JsonlDecoder(LineDecoder):
    name = "jsonl"
    max_line = MAX_LINE

    def __init__(self, ctx: SourceContext) -> None:
        super().__init__(ctx)
        self.clock = -float("inf")

    @staticmethod
    def parse_frame(line: bytes) -> Record | None:
        """One line as a record (None for a blank line); FrameError if it is not one."""
        try:
            text = line.decode("utf-8").strip()
        except UnicodeDecodeError as err:
            raise FrameError(f"not UTF-8 at byte {err.start}") from err
        if not text:
            return None
        try:
            record = parse_record(json.loads(text))
        except RecordError as err:
            raise FrameError(str(err)) from err
        except (ValueError, RecursionError) as err:
            raise FrameError(f"not JSON ({type(err).__name__})") from err
        if isinstance(record, GeoFix | GeoAnchor | GeoOrigin):
            # a live source has no log-wide frame to place WGS84 in (docs/log-format.md)
            raise FrameError("WGS84 records are read from log files, not live devices")
        return record

    def _feed(self, data: bytes, t: float) -> list[Record]:
        out = []
        for _, record in self._parsed(data):
            if record is None or not self.plausible(record):
                continue
            rt = record_time(record)
            if rt is not None and rt < self.clock - MAX_LATE_S:
                self.frame_bad(FrameError("out of order (more than 1 s late)"))
                continue
            self.clock = max(self.clock, rt if rt is not None else self.clock)
            self.frame_ok()
            out.append(record)
        return out

    @classmethod
    def looks_like(cls, data: bytes) -> bool:
        for line in data.split(b"\n")[:-1]:  # whole lines only
            try:
                obj = json.loads(line)
            except (ValueError, RecursionError):
                continue
            if isinstance(obj, dict) and "type" in obj:
                return True
        return False
