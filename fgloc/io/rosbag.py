"""`fgloc import rosbag`: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) into the log format.

Bags are read with the pure-Python `rosbags` library (no ROS install). The map
(`fgloc.io.rosmap`, docs/rosbag.md) says which topic becomes which record. The bag is only
read; the outputs are `DIR/log.jsonl.gz` (anchors first, then every timed record in time
order) and, where the map has `truth` topics, `DIR/truth.jsonl.gz`.

- **Time order.** Messages come in the order the bag received them, but a record's time is
  usually its header's stamp, which another topic's may overtake. Records wait in a buffer
  until records `reorder_s` later have been seen. One that comes after a record more than
  1 s later than it was written is skipped and counted: the format allows 1 s.
- **Bounded.** The buffer holds at most `MAX_PENDING` records (beyond, the oldest is written
  early); anchors and other untimed records are kept once each, at most `MAX_UNTIMED`.
- **Bad messages.** A message that cannot be read, or whose values do not make a record the
  log format accepts (the reader's own checks and plausibility bands), is skipped and
  counted with its number in the bag (`--strict`: the first is an error).
"""

from __future__ import annotations

import heapq
import itertools
import json
import os
import statistics
from collections import Counter, defaultdict, deque
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fgloc.core.errors import (
    FglocError,
    Interrupted,
    LogFormatError,
    UnsafeOutputError,
)
from fgloc.core.limits import DEFAULT_LIMITS, PlausibilityLimits
from fgloc.io.live.mapping import MappingError
from fgloc.io.logformat import ReadReport, reproducible_gz
from fgloc.io.names import ROSBAG_IMPORT
from fgloc.io.outputs import own_files
from fgloc.io.rosmap import (
    BagMap,
    MapPathError,
    MessageValueError,
    read_bag_map,
    record_objects,
)
from fgloc.io.rosread import Undecoded, decoded, open_bag, read_messages
from fgloc.io.schema import parse_record, record_line

LATE_OK_S = 1.0  # the log format's allowance for a late record
MAX_PENDING = 500_000  # records waiting for their place in time order
MAX_UNTIMED = 100_000  # distinct anchors (and other untimed records) kept for the head
CLOCK_WARN_S = 60.0  # topics whose stamps sit this far apart from each other's: warned
STAMP_JUMP_S = 30.0  # a stamp this far off its topic's recent stamps (against the bag's
STAMP_HISTORY = 51  # clock, over this many) is a glitch: skipped, and orders nothing


@dataclass
class BagImport:
    """What an import read, wrote and skipped."""

    bag: Path
    log_path: Path
    truth_path: Path | None
    report: ReadReport
    written: Counter[str] = field(default_factory=Counter)
    per_topic: Counter[str] = field(default_factory=Counter)
    unmapped: dict[str, tuple[str, int]] = field(default_factory=dict)
    absent: list[str] = field(default_factory=list)
    early: int = 0  # written before their time because the buffer was full
    offsets: dict[str, float] = field(default_factory=dict)  # median stamp - bag time, s
    unused_ids: list[str] = field(default_factory=list)

    def summary(self) -> str:
        counts = ", ".join(f"{n} {kind}" for kind, n in sorted(self.written.items())) or "nothing"
        outs = [str(self.log_path)] + ([str(self.truth_path)] if self.truth_path else [])
        rows = [f"{self.bag}: {counts} -> {', '.join(outs)}"]
        rows += [f"  {topic}: {n} messages" for topic, n in sorted(self.per_topic.items())]
        if self.report.bad:
            rows.append(self.report.summary(show=3))
        else:
            rows += [f"  warning: {w}" for w in self.report.warnings]
        for topic, (kind, n) in sorted(self.unmapped.items()):
            rows.append(f"  not in the map: {topic} ({kind}, {n} messages)")
        if self.early:
            rows.append(f"  {self.early} records written before their time (buffer full)")
        if self.unused_ids:
            rows.append(f"  warning: the map's ids never matched: {', '.join(self.unused_ids)}")
        return "\n".join(rows)


class _Order:
    """Records waiting for their place in time order, written once `reorder_s` of later
    records have been seen (or the buffer is full)."""

    def __init__(self, stream: IO[str], reorder_s: float) -> None:
        self.stream, self.reorder_s = stream, reorder_s
        self.heap: list[tuple[float, int, str]] = []
        self.seq = 0
        self.newest = -float("inf")
        self.written_t = -float("inf")
        self.early = 0

    def late_by(self, t: float) -> float:
        """How far `t` is behind what was written already (> LATE_OK_S: it is skipped)."""
        return self.written_t - t

    def push(self, t: float, line: str) -> None:
        heapq.heappush(self.heap, (t, self.seq, line))
        self.seq += 1
        self.newest = max(self.newest, t)
        while self.heap and (
            self.heap[0][0] <= self.newest - self.reorder_s or len(self.heap) > MAX_PENDING
        ):
            if self.heap[0][0] > self.newest - self.reorder_s:
                self.early += 1
            self._write(heapq.heappop(self.heap))

    def flush(self) -> None:
        while self.heap:
            self._write(heapq.heappop(self.heap))

    def _write(self, item: tuple[float, int, str]) -> None:
        self.written_t = max(self.written_t, item[0])
        self.stream.write(item[2])


def import_rosbag(
    bag: Path,
    bag_map: BagMap | Path,
    out_dir: Path,
    strict: bool = False,
    limits: PlausibilityLimits = DEFAULT_LIMITS,
) -> BagImport:
    """Convert `bag` by `bag_map` into `out_dir/log.jsonl.gz` (and `truth.jsonl.gz` where
    the map has truth topics); see the module's docstring. The map is checked against each
    topic's first message before anything is written; the files are written as `.part` and
    renamed once whole."""
    bag, out_dir = Path(bag), Path(out_dir)
    bmap = bag_map if isinstance(bag_map, BagMap) else read_bag_map(Path(bag_map))
    _refuse_out_in_bag(bag, out_dir)
    has_truth = any(t.record == "truth" for t in bmap.topics.values())
    names = ROSBAG_IMPORT.names
    result = BagImport(
        bag,
        out_dir / names[0],
        out_dir / names[1] if has_truth else None,
        ReadReport(source=f"{bag} (the mapped topics' messages, numbered as read)"),
    )
    with open_bag(bag, bmap.types) as reader:
        conns = _mapped(reader, bmap, result)
        _check_map(bag, reader, conns, bmap)
        untimed = [c for c in conns if not bmap.topics[c.topic].timed]
        timed = [c for c in conns if bmap.topics[c.topic].timed]
        parts = [out_dir / names[2], out_dir / names[3]]
        with own_files(out_dir, ROSBAG_IMPORT, [bag]):
            try:
                head = _untimed_lines(reader, untimed, bmap, result, strict, limits)
                with reproducible_gz(parts[0]) as log_stream:
                    for line, kind in head:
                        log_stream.write(line)
                        result.written[kind] += 1
                    truth_file = reproducible_gz(parts[1]) if has_truth else nullcontext(None)
                    with truth_file as truth_stream:
                        _timed(
                            reader, timed, bmap, result, log_stream, truth_stream, strict, limits
                        )
                os.replace(parts[0], result.log_path)
                if result.truth_path is not None:
                    os.replace(parts[1], result.truth_path)
            except BaseException:
                for part in parts:  # no log that looks whole
                    part.unlink(missing_ok=True)
                raise
    _clock_warnings(result)
    result.unused_ids = bmap.unused_ids()
    return result


def _refuse_out_in_bag(bag: Path, out_dir: Path) -> None:
    """DIR may not be the bag, nor inside a ROS 2 bag's folder."""
    bag_r, out_r = bag.resolve(), out_dir.resolve()
    if out_r == bag_r or (bag_r.is_dir() and bag_r in out_r.parents):
        raise UnsafeOutputError(f"--out {out_dir} is the bag {bag} or inside it: choose another")


def _mapped(reader: Any, bmap: BagMap, result: BagImport) -> list[Any]:
    """The connections of the map's topics; what the map names and the bag lacks (and the
    reverse) is said. None of the map's topics in the bag is a MappingError."""
    topics = reader.topics
    result.absent = sorted(set(bmap.topics) - set(topics))
    result.unmapped = {
        name: (str(info.msgtype), int(info.msgcount))
        for name, info in topics.items()
        if name not in bmap.topics
    }
    if len(result.absent) == len(bmap.topics):
        raise MappingError(
            f"none of the map's topics is in {result.bag}; it has "
            + ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(topics.items()))
        )
    for name in result.absent:
        result.report.warn(f"the map's topic {name} is not in the bag")
    for name in bmap.topics:
        if name in topics:
            result.per_topic[name] += 0  # listed, with 0 messages if it has none
    return [c for c in reader.connections if c.topic in bmap.topics]


def _check_map(bag: Path, reader: Any, conns: list[Any], bmap: BagMap) -> None:
    """Each mapped topic's type is known and its first message has every path the map
    names: a MappingError before anything is written, not a log of nothing."""
    known = reader.typestore.fielddefs
    for conn in conns:
        if conn.msgtype not in known:
            raise MappingError(
                f"topic {conn.topic}: the bag does not define {conn.msgtype}; give its .msg "
                "definition under the map's 'types'"
            )
        for _, stamp_ns, raw in itertools.islice(read_messages(bag, reader, [conn]), 1):
            message = decoded(reader, raw, conn.msgtype)
            if isinstance(message, Undecoded):
                continue  # counted when it is read
            try:
                for _ in itertools.islice(
                    record_objects(bmap.topics[conn.topic], bmap, message, stamp_ns / 1e9), 3
                ):
                    pass
            except MapPathError as err:
                raise MappingError(f"topic {conn.topic} ({conn.msgtype}): {err}") from None
            except MessageValueError:
                pass
    bmap.used_ids.clear()  # the check's matches are not the import's


def _messages(
    bag: Path, reader: Any, conns: list[Any], result: BagImport, strict: bool
) -> Iterator[tuple[int, Any, float, Any]]:
    """(number as read, connection, bag time s, message) of each message that decodes; one
    that does not is skipped and counted."""
    if not conns:
        return
    for conn, stamp_ns, raw in read_messages(bag, reader, conns):
        result.report.lines += 1
        number = result.report.lines
        result.per_topic[conn.topic] += 1
        message = decoded(reader, raw, conn.msgtype)
        if isinstance(message, Undecoded):
            _bad(result, number, conn.topic, f"{message.reason} ({conn.msgtype})", "", strict)
            continue
        yield number, conn, round(stamp_ns / 1e9, 9), message


def _objects(
    bmap: BagMap,
    topic: str,
    message: Any,
    bag_t: float,
    number: int,
    result: BagImport,
    strict: bool,
) -> Iterator[dict[str, Any]]:
    try:
        yield from record_objects(bmap.topics[topic], bmap, message, bag_t)
    except MapPathError as err:
        raise MappingError(f"topic {topic} ({type(message).__name__}): {err}") from None
    except MessageValueError as err:
        _bad(result, number, topic, str(err), "", strict)


def _bad(result: BagImport, number: int, topic: str, reason: str, text: str, strict: bool) -> None:
    if strict:
        raise LogFormatError(str(result.bag), number, f"{topic}: {reason}")
    result.report.add_bad(number, f"{topic}: {reason}", text)


def _checked(
    obj: dict[str, Any], number: int, topic: str, result: BagImport, strict: bool, limits: Any
) -> tuple[Any, str] | None:
    """The record and its line, or None (skipped and counted) where the log format refuses it."""
    try:
        record = parse_record(obj, limits)
        return record, record_line(record)
    except Interrupted:
        raise
    except FglocError as err:
        _bad(result, number, topic, str(err), _preview(obj), strict)
    except (TypeError, ValueError, OverflowError) as err:
        _bad(result, number, topic, f"not a record ({err})", _preview(obj), strict)
    return None


def _preview(obj: dict[str, Any]) -> str:
    try:
        return json.dumps(obj, default=repr)[:200]
    except (TypeError, ValueError):
        return repr(obj)[:200]


def _untimed_lines(
    reader: Any, conns: list[Any], bmap: BagMap, result: BagImport, strict: bool, limits: Any
) -> list[tuple[str, str]]:
    """The map's anchors, then each distinct untimed record of the bag's untimed topics; an
    anchor again at another position is skipped and counted (the first is kept)."""
    seen: dict[str, str] = {}
    anchors: dict[str, str] = {}
    for obj in bmap.anchors:
        line = record_line(parse_record(obj, limits))  # checked when the map was read
        seen.setdefault(line, "anchor")
        anchors.setdefault(obj["id"], line)
    for number, conn, bag_t, message in _messages(result.bag, reader, conns, result, strict):
        for obj in _objects(bmap, conn.topic, message, bag_t, number, result, strict):
            checked = _checked(obj, number, conn.topic, result, strict, limits)
            if checked is None or checked[1] in seen:
                continue
            record, line = checked
            node = str(getattr(record, "id", ""))
            is_anchor = obj["type"] in ("anchor", "geo_anchor")
            if is_anchor and anchors.setdefault(node, line) != line:
                why = f"anchor {node!r} again at another position (the first is kept)"
                _bad(result, number, conn.topic, why, line, strict)
                continue
            if len(seen) >= MAX_UNTIMED:
                _bad(
                    result,
                    number,
                    conn.topic,
                    f"more than {MAX_UNTIMED} untimed records",
                    "",
                    strict,
                )
                continue
            result.report.records += 1
            seen[line] = obj["type"]
    return list(seen.items())


class _Stamps:
    """Each topic's recent offsets of its stamps from the bag's clock: a stamp far off them
    is a glitch (a clock jump of one message), not a reason to reorder everything."""

    def __init__(self) -> None:
        self.recent: dict[str, deque[float]] = defaultdict(lambda: deque(maxlen=STAMP_HISTORY))
        self.first: dict[str, list[float]] = defaultdict(list)

    def off_by(self, topic: str, offset: float) -> float:
        """How far `offset` is from the topic's recent median (0 until it has five)."""
        recent = self.recent[topic]
        jump = abs(offset - statistics.median(recent)) if len(recent) >= 5 else 0.0
        recent.append(offset)  # a lasting change of clock is followed, after half the history
        if len(self.first[topic]) < 1000:
            self.first[topic].append(offset)
        return jump


def _timed(
    reader: Any,
    conns: list[Any],
    bmap: BagMap,
    result: BagImport,
    log_stream: IO[str],
    truth_stream: IO[str] | None,
    strict: bool,
    limits: Any,
) -> None:
    orders = {"log": _Order(log_stream, bmap.reorder_s)}
    if truth_stream is not None:
        orders["truth"] = _Order(truth_stream, bmap.reorder_s)
    stamps = _Stamps()
    for number, conn, bag_t, message in _messages(result.bag, reader, conns, result, strict):
        for obj in _objects(bmap, conn.topic, message, bag_t, number, result, strict):
            checked = _checked(obj, number, conn.topic, result, strict, limits)
            if checked is None:
                continue
            record, line = checked
            jump = stamps.off_by(conn.topic, record.t - bag_t)
            if jump > STAMP_JUMP_S:
                why = f"a stamp off its topic's clock (by {jump:.3g} s against the bag's)"
                _bad(result, number, conn.topic, why, line, strict)
                continue
            order = orders["truth" if obj["type"] == "truth" else "log"]
            late = order.late_by(record.t)
            if late > LATE_OK_S:
                why = (
                    f"earlier than records already written (by {late:.3g} s: raise the map's "
                    f"reorder_s above {bmap.reorder_s:g})"
                )
                _bad(result, number, conn.topic, why, line, strict)
                continue
            if late > 0:
                result.report.late_used += 1
            order.push(record.t, line)
            result.report.records += 1
            result.written[obj["type"]] += 1
    for order in orders.values():
        order.flush()
        result.early += order.early
    result.offsets = {k: statistics.median(v) for k, v in stamps.first.items() if v}


def _clock_warnings(result: BagImport) -> None:
    """Topics whose stamps are on clocks far apart (a sensor's own clock beside ROS time):
    their records cannot be put in one time order."""
    if len(result.offsets) < 2:
        return
    ordered = sorted(result.offsets.items(), key=lambda kv: kv[1])
    (lo_topic, lo), (hi_topic, hi) = ordered[0], ordered[-1]
    if hi - lo > CLOCK_WARN_S:
        result.report.warn(
            f"{hi_topic}'s times are {hi - lo:.3g} s ahead of {lo_topic}'s against the bag's "
            "clock: they are on different clocks (set 'time: bag' on one of them)"
        )
