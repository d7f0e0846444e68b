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

import gzip
import heapq
import io
import json
import statistics
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fgloc.core.errors import FglocError, LogFormatError, OutputError
from fgloc.core.limits import DEFAULT_LIMITS, PlausibilityLimits
from fgloc.io.live.mapping import MappingError
from fgloc.io.logformat import ReadReport
from fgloc.io.names import IMPORT
from fgloc.io.outputs import own_files
from fgloc.io.rosmap import (
    BagMap,
    MapPathError,
    MessageValueError,
    fields_of,
    plain,
    read_bag_map,
    record_objects,
)
from fgloc.io.schema import parse_record, record_line

LATE_OK_S = 1.0  # the log format's allowance for a late record
MAX_PENDING = 500_000  # records waiting for their place in time order
MAX_UNTIMED = 100_000  # distinct anchors (and other untimed records) kept for the head
CLOCK_WARN_S = 60.0  # topics whose stamps sit this far apart from each other's: warned
SHOW_FIELDS = 60  # `--list`: field lines shown per topic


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
        return "\n".join(rows)


def _bag_error(bag: Path, err: BaseException) -> LogFormatError:
    return LogFormatError(str(bag), 0, f"not a readable ROS bag ({err})")


@contextmanager
def open_bag(bag: Path, types: dict[str, str] | None = None) -> Iterator[Any]:
    """An open `rosbags` AnyReader of a ROS 1 `.bag`, a ROS 2 bag folder or a `.mcap` file
    (typed errors for anything else). Types the bag does not define come from `types` (name
    -> .msg definition), then from the standard messages (ROS 1 Noetic's, ROS 2 Humble's)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise LogFormatError(str(bag), 0, "no such bag")
    store = get_typestore(Stores.ROS1_NOETIC if bag.suffix == ".bag" else Stores.ROS2_HUMBLE)
    for name, text in (types or {}).items():
        try:
            store.register(get_types_from_msg(text, name))
        except (TypesysError, ValueError) as err:
            raise MappingError(f"the map's type {name}: not a .msg definition ({err})") from err
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError, AssertionError) as err:
        raise _bag_error(bag, err) from err
    try:
        known = set(reader.typestore.fielddefs)
        missing = {k: v for k, v in store.fielddefs.items() if k not in known}
        if missing:
            reader.typestore.register(missing)
        yield reader
    finally:
        reader.close()


def describe_bag(bag: Path, types: dict[str, str] | None = None) -> str:
    """Each topic's type and message count, and its first message's fields and values: what
    a map is written from."""
    rows: list[str] = []
    with open_bag(bag, types) as reader:
        topics = reader.topics
        rows.append(f"{bag}: {len(topics)} topics, {reader.message_count} messages")
        firsts: dict[str, Any] = {}
        for conn, _, raw in reader.messages():
            if conn.topic in firsts:
                if len(firsts) == len(topics):
                    break
                continue
            try:
                firsts[conn.topic] = reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                firsts[conn.topic] = f"<cannot decode: {err}>"
            if len(firsts) == len(topics):
                break
        for topic, info in sorted(topics.items()):
            rows.append(f"{topic}  {info.msgtype}  {info.msgcount} messages")
            msg = firsts.get(topic)
            lines = list(_walk(msg, "")) if msg is not None else []
            rows += [f"    {line}" for line in lines[:SHOW_FIELDS]]
            if len(lines) > SHOW_FIELDS:
                rows.append(f"    ... {len(lines) - SHOW_FIELDS} more")
    return "\n".join(rows)


def _walk(obj: Any, prefix: str, depth: int = 0) -> Iterator[str]:
    names = fields_of(obj)
    if (names and not (hasattr(obj, "sec") and hasattr(obj, "nanosec"))) and depth < 8:
        for name in names:
            yield from _walk(getattr(obj, name), f"{prefix}.{name}" if prefix else name, depth + 1)
        return
    value = plain(obj)
    if isinstance(value, list | tuple) and value and fields_of(value[0]):
        yield f"{prefix}: a list of {len(value)}"
        yield from _walk(value[0], f"{prefix}[0]", depth + 1)
        return
    text = repr(value)
    yield f"{prefix} = {text if len(text) <= 70 else text[:67] + '...'}"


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


@contextmanager
def _gz_text(path: Path) -> Iterator[IO[str]]:
    """A `.jsonl.gz` with no time of writing in its header: the same bag and map write the
    same bytes."""
    try:
        with (
            gzip.GzipFile(path, "wb", mtime=0) as binary,
            io.TextIOWrapper(binary, encoding="utf-8") as stream,
        ):
            yield stream
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err}") from err


def import_rosbag(
    bag: Path,
    bag_map: BagMap | Path,
    out_dir: Path,
    strict: bool = False,
    limits: PlausibilityLimits = DEFAULT_LIMITS,
) -> BagImport:
    """Convert `bag` by `bag_map` into `out_dir/log.jsonl.gz` (and `truth.jsonl.gz` where
    the map has truth topics); see the module's docstring."""
    bag, out_dir = Path(bag), Path(out_dir)
    bmap = bag_map if isinstance(bag_map, BagMap) else read_bag_map(Path(bag_map))
    has_truth = any(t.record == "truth" for t in bmap.topics.values())
    result = BagImport(
        bag,
        out_dir / IMPORT.names[0],
        out_dir / IMPORT.names[1] if has_truth else None,
        ReadReport(source=f"{bag} (numbered by message, in the bag's order)"),
    )
    with open_bag(bag, bmap.types) as reader:
        topics = reader.topics
        result.absent = sorted(set(bmap.topics) - set(topics))
        result.unmapped = {
            name: (str(info.msgtype), int(info.msgcount))
            for name, info in topics.items()
            if name not in bmap.topics
        }
        if len(result.absent) == len(bmap.topics):
            raise MappingError(
                f"none of the map's topics is in {bag}; it has "
                + ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(topics.items()))
            )
        for name in result.absent:
            result.report.warn(f"the map's topic {name} is not in the bag")
        untimed_conns = [c for c in reader.connections if _untimed(bmap, c.topic)]
        timed_conns = [
            c for c in reader.connections if c.topic in bmap.topics and not _untimed(bmap, c.topic)
        ]
        with own_files(out_dir, IMPORT, [bag]):
            head = _untimed_lines(reader, untimed_conns, bmap, result, strict, limits)
            with _gz_text(result.log_path) as log_stream:
                truth_ctx = _gz_text(result.truth_path) if result.truth_path else None
                truth_stream = truth_ctx.__enter__() if truth_ctx else None
                try:
                    for line, kind in head:
                        log_stream.write(line)
                        result.written[kind] += 1
                    _timed(
                        reader, timed_conns, bmap, result, log_stream, truth_stream, strict, limits
                    )
                finally:
                    if truth_ctx is not None:
                        truth_ctx.__exit__(None, None, None)
    _clock_warnings(result)
    return result


def _untimed(bmap: BagMap, topic: str) -> bool:
    tmap = bmap.topics.get(topic)
    return tmap is not None and not tmap.timed


def _messages(
    reader: Any, conns: list[Any], result: BagImport, strict: bool
) -> Iterator[tuple[int, Any, float, Any]]:
    """(number in the bag's order, connection, bag time s, message) of each message that
    decodes; one that does not is skipped and counted."""
    if not conns:
        return
    for conn, stamp_ns, raw in reader.messages(connections=conns):
        result.report.lines += 1
        number = result.report.lines
        result.per_topic[conn.topic] += 1
        try:
            message = reader.deserialize(raw, conn.msgtype)
        except Exception as err:
            _bad(result, number, conn.topic, f"cannot decode {conn.msgtype} ({err})", "", strict)
            continue
        yield number, conn, stamp_ns * 1e-9, message


def _objects(
    bmap: BagMap,
    topic: str,
    message: Any,
    bag_t: float,
    number: int,
    result: BagImport,
    strict: bool,
) -> list[dict[str, Any]]:
    try:
        return record_objects(bmap.topics[topic], bmap, message, bag_t)
    except MapPathError as err:
        raise MappingError(f"topic {topic} ({type(message).__name__}): {err}") from None
    except MessageValueError as err:
        _bad(result, number, topic, str(err), "", strict)
        return []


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
    """The map's anchors, then each distinct untimed record of the bag's untimed topics."""
    seen: dict[str, str] = {}
    for obj in bmap.anchors:
        try:
            seen.setdefault(record_line(parse_record(obj, limits)), "anchor")
        except FglocError as err:
            raise MappingError(f"the map's anchor {obj['id']!r}: {err}") from err
    for number, conn, bag_t, message in _messages(reader, conns, result, strict):
        for obj in _objects(bmap, conn.topic, message, bag_t, number, result, strict):
            checked = _checked(obj, number, conn.topic, result, strict, limits)
            if checked is None:
                continue
            result.report.records += 1
            if checked[1] not in seen and len(seen) >= MAX_UNTIMED:
                _bad(
                    result,
                    number,
                    conn.topic,
                    f"more than {MAX_UNTIMED} untimed records",
                    "",
                    strict,
                )
                continue
            seen.setdefault(checked[1], obj["type"])
    return list(seen.items())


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
    offsets: dict[str, list[float]] = defaultdict(list)
    for number, conn, bag_t, message in _messages(reader, conns, result, strict):
        for obj in _objects(bmap, conn.topic, message, bag_t, number, result, strict):
            checked = _checked(obj, number, conn.topic, result, strict, limits)
            if checked is None:
                continue
            record, line = checked
            order = orders["truth" if obj["type"] == "truth" else "log"]
            late = order.late_by(record.t)
            if late > LATE_OK_S:
                why = (
                    f"{late:.3g} s earlier than records already written "
                    f"(raise the map's reorder_s above {bmap.reorder_s:g})"
                )
                _bad(result, number, conn.topic, why, line, strict)
                continue
            if len(offsets[conn.topic]) < 1000:
                offsets[conn.topic].append(record.t - bag_t)
            order.push(record.t, line)
            result.report.records += 1
            result.written[obj["type"]] += 1
    for order in orders.values():
        order.flush()
        result.early += order.early
    result.offsets = {k: statistics.median(v) for k, v in offsets.items() if v}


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
