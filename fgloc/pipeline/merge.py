"""Several sources as one record stream, cut into rounds, the same live and in replay.

The merge rule. Events of all sources are taken in arrival order (one sequence number, given
under one lock with the host arrival time). A protocol whose frames carry no time
(dwm1001-shell, dwm1001-tlv) gives its records the host arrival time of the frame's last
byte (Unix s). A device that timestamps its records (jsonl) keeps its own times when every
source does (they share a clock, e.g. one gateway); when they are mixed, each timestamping
device's clock is put on the host clock by one offset, fixed at its first record: host
arrival minus its `t`. Records then go into rounds as `fgloc track` cuts a log (a round closes
when a record at or past its end arrives, here only once it holds a measurement between
nodes), and also when every link has been quiet for
`idle_s` (10 ms) after a byte, if the round holds a measurement between nodes (a range, not
only fixes and heights): a live round need not wait for the next round's first byte. A
DWM1001 report (a `lec` line, a `dwm_loc_get` answer) is its device's whole ranging round:
the round closes right after it, without the idle wait.
Both rules read only arrival times and bytes that are in the captures, so a replay cuts the
same rounds and gives the same estimates, bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from fgloc.core.records import Altitude, Anchor, Attitude, Fix, Odometry, Record, record_time
from fgloc.core.timebase import TIME_EPS_S
from fgloc.io.live.capture import EVENT, RX, Frame
from fgloc.io.live.protocols import Decoder

IDLE_S = 0.010
_ABSOLUTE = (Anchor, Fix, Altitude, Attitude)


class Frames(Protocol):
    def next(self, deadline: float | None) -> Frame | bool | None:
        """The next frame; None once `deadline` (host time) passed with none; False at the end."""
        ...


class RecordSink(Protocol):
    def write(self, records: list[Record]) -> None: ...


@dataclass
class LinkStats:
    """How one link behaved: up or down, its gaps and reconnects."""

    state: str = "up"
    reconnects: int = 0
    gaps_s: list[float] = field(default_factory=list)
    last_down: str | None = None
    rx_bytes: int = 0

    def document(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "reconnects": self.reconnects,
            "gap_s_total": round(sum(self.gaps_s), 3),
            "gap_s_longest": round(max(self.gaps_s, default=0.0), 3),
            "last_down": self.last_down,
            "rx_bytes": self.rx_bytes,
        }


class LiveStream:
    """Frames in, rounds of records out; remembers the arrival time of each round's last byte
    (for the byte-to-estimate latency) and every link's counts."""

    def __init__(
        self,
        frames: Frames,
        decoders: list[Decoder],
        sink: RecordSink | None = None,
        idle_s: float = IDLE_S,
    ) -> None:
        self.frames, self.decoders, self.sink, self.idle_s = frames, decoders, sink, idle_s
        self.links = [LinkStats() for _ in decoders]
        timestamped = [d.name == "jsonl" for d in decoders]
        self._shift = not all(timestamped)
        self._offsets: list[float | None] = [None] * len(decoders)
        self._timestamped = timestamped
        self.round_arrival: float | None = None
        self.records = 0
        self.events: Counter[str] = Counter()
        self.problems: list[str] = []
        self.resumed: list[tuple[int, float]] = []  # (source, host time a link came back)

    def rounds(self, period_s: float) -> Iterator[list[Record]]:
        current: list[Record] = []
        arrival = 0.0
        origin: float | None = None
        index = -math.inf
        t_rx: float | None = None
        while True:
            quiet = _measures(current) and t_rx is not None
            deadline = t_rx + self.idle_s if quiet and t_rx is not None else None
            frame = self.frames.next(deadline)
            if frame is False:
                break
            if frame is None or frame is True:
                if _measures(current):
                    self.round_arrival = arrival
                    yield current
                    current = []
                continue
            if frame.kind == EVENT:
                self._event(frame)
                continue
            if frame.kind != RX:
                continue
            if _measures(current) and t_rx is not None and frame.t - t_rx >= self.idle_s:
                self.round_arrival = arrival
                yield current
                current = []
            t_rx = frame.t
            self.links[frame.source].rx_bytes += len(frame.data)
            records = self._records(frame)
            for record in records:
                t = record_time(record)
                if t is not None and math.isfinite(t):
                    origin = t if origin is None else origin
                    k = math.floor((t - origin + TIME_EPS_S) / period_s)
                    if k > index:
                        if _measures(current):
                            self.round_arrival = arrival
                            yield current
                            current = []
                        index = k
                current.append(record)
                arrival = frame.t
            if records and self.decoders[frame.source].report_is_round and _measures(current):
                self.round_arrival = arrival  # a device's report is a whole ranging round
                yield current
                current = []
        if current:
            self.round_arrival = arrival
            yield current

    def _records(self, frame: Frame) -> list[Record]:
        decoder = self.decoders[frame.source]
        had_problem = decoder.problem
        records = decoder.feed(frame.data, frame.t)
        if decoder.problem and decoder.problem != had_problem:
            self.problems.append(decoder.problem)
        if self._shift and self._timestamped[frame.source]:
            records = [self._on_host_clock(frame, r) for r in records]
        self.records += len(records)
        if self.sink is not None and records:
            self.sink.write(records)
        return records

    def _on_host_clock(self, frame: Frame, record: Record) -> Record:
        t = record_time(record)
        if t is None:
            return record
        offset = self._offsets[frame.source]
        if offset is None:
            offset = self._offsets[frame.source] = frame.t - t
        if isinstance(record, Odometry):
            return dataclasses.replace(record, t=t + offset, t0=record.t0 + offset)
        return dataclasses.replace(record, t=t + offset)  # type: ignore[arg-type]

    def _event(self, frame: Frame) -> None:
        try:
            doc = json.loads(frame.data)
        except ValueError:
            return
        link = self.links[frame.source]
        if doc.get("link") == "down":
            link.state, link.last_down = "down", str(doc.get("reason"))
            self.events["link_down"] += 1
        elif doc.get("link") == "up":
            link.state = "up"
            link.reconnects += 1
            link.gaps_s.append(float(doc.get("gap_s", 0.0)))
            self.decoders[frame.source].reset()
            self.resumed.append((frame.source, frame.t))
            self.events["link_up"] += 1

    def document(self, names: list[str]) -> dict[str, Any]:
        """The `live` section of `status.json`: per source its link and parser counts."""
        return {
            "records": self.records,
            "problems": self.problems[-10:],
            "sources": [
                {
                    "source": name,
                    "protocol": d.name,
                    **link.document(),
                    "parser": {
                        k: v for k, v in sorted(d.counts.items()) if k != "frames_since_connect"
                    },
                }
                for name, d, link in zip(names, self.decoders, self.links, strict=True)
            ],
        }


def _measures(records: list[Record]) -> bool:
    """Whether a round holds a measurement between nodes (a range, a peer, a TDoA...): an
    idle cut closes only such a round. A fix or a height alone waits for the next ranges
    (updates of a fix alone cost accuracy: the UAV entered and moved on its GPS, and its
    ranges then arrived to a graph that had moved on)."""
    return any(not isinstance(r, _ABSOLUTE) for r in records)


class ReplayFrames:
    """The frames of captures, in seq order, as a `Frames` that never waits."""

    def __init__(self, frames: Iterator[Frame]) -> None:
        self._frames = frames

    def next(self, deadline: float | None) -> Frame | bool | None:
        return next(self._frames, False)


def merge_logs(paths: list[str], limits: Any = None) -> tuple[Iterator[Record], Any]:
    """Several log files on one clock as one stream in time order (untimed records, the
    anchors, first), with one read report for them all; `limits`: the reader's plausibility
    bands (the configuration's `limits` section; None: the reader's defaults)."""
    import heapq

    from fgloc.io.geo import GeoFrame
    from fgloc.io.logformat import DEFAULT_LIMITS, ReadReport
    from fgloc.pipeline.loop import read_records

    bands = DEFAULT_LIMITS if limits is None else limits
    frame = GeoFrame()  # one ENU frame for every file's geo records
    streams, reports = zip(*(read_records(p, limits=bands, geo=frame) for p in paths), strict=True)
    report = ReadReport(source=", ".join(paths), geo=frame)

    def keyed(i: int, records: Iterator[Record]) -> Iterator[tuple[float, int, Record]]:
        for r in records:
            t = record_time(r)
            yield (-math.inf if t is None else t, i, r)

    def merged() -> Iterator[Record]:
        for _, _, r in heapq.merge(*(keyed(i, s) for i, s in enumerate(streams))):
            yield r
        for part in reports:
            report.lines += part.lines
            report.records += part.records
            report.bad += part.bad
            report.by_reason.update(part.by_reason)
            report.first_bad += part.first_bad

    return merged(), report
