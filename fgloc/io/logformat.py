"""Reader and writer of the fgloc measurement log format (v1): JSON Lines, plain or gzip.

The reader is total: for any bytes, every non-blank line becomes a record or a bad line that is
counted by reason and reported with its true line number (the first few in full); nothing else
comes out of it. `strict=True` turns the first bad line into a `LogFormatError`. A line is bad
when it is not UTF-8, longer than 1 MiB, not a JSON object (or nested too deep, or holding an
integer literal too long to convert), not a known record, a field is missing, of the wrong type
or out of range (times must lie within ±1e12 s; the fields and their checks: `fgloc.io.schema`),
beyond a physical plausibility limit (`fgloc.core.limits`: a range of 4.3e6 m, a sigma of
1e200), or it breaks the time order below. A gzip
stream that turns out corrupt or truncated keeps every record before the bad byte and counts
the corruption as one bad line, where it happened.

Time order. The contract: records come in time order, except that one may be up to
`max_late_s` (1 s) late. The reader keeps the log's clock, the newest accepted time:

- a record up to `max_late_s` behind the clock or ahead of it is used (and moves the clock);
- a record more than `max_late_s` behind is bad ("out of order");
- a record more than `max_late_s` ahead is a jump, held (with every record after it, so that
  records still come out in file order) until the next timed records decide it. The first one
  at or after jump - `max_late_s` confirms it: the clock jumps there (a real gap). If instead
  `HOLD_RECORDS` (3) timed records in a row stay behind the jump, it is refuted: the held record
  is bad ("from the future") and the clock stays. A jump still open at the end of the log (or
  after `HOLD_LINES` held records) is confirmed unless a record already stayed behind it.

The log's first timed record is a jump from nowhere, so a far-future first record cannot rule
the whole log either, and a far-past first record (t=0, then 1.7e9...) is a real gap. One lone
record (or a run shorter than `HOLD_RECORDS`) cannot move the clock; two far-future records in
a row confirm each other, and the records after them are then out of order. A held jump costs
latency on a live source (its records wait for the next timed record), and in strict mode a
later bad line can raise before a held jump is found bad.

A clock that jumps back (a logger's clock reset, two files joined) leaves every record after it
out of order until the log catches up. `BACK_JUMP_RUN` (3) or more timed records in a row that
are out of order become one warning in the report, naming the jump, its line and how many lines
it cost (the first `KEEP_WARNINGS`; the others are counted).
"""

from __future__ import annotations

import bisect
import gzip
import io
import json
import math
import re
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fgloc.core.errors import LogFormatError, OutputError, RecordError
from fgloc.core.limits import DEFAULT_LIMITS, Limits, PlausibilityLimits, check_limits
from fgloc.core.reasons import Skip, out_of_order
from fgloc.core.records import Record, record_time
from fgloc.io.geo import GeoFrame
from fgloc.io.schema import (
    MAX_ABS_TIME_S,
    SCHEMA,
    finite_estimates,
    parse_record,
    record_line,
    record_to_json,
)
from fgloc.io.sources import MAX_LINE_BYTES, FileSource, LineFault

# what the log format's modules offer, here under the name of the format (a reader of a log
# needs only this module)
__all__ = [
    "DEFAULT_LIMITS",
    "MAX_ABS_TIME_S",
    "MAX_LATE_S",
    "SCHEMA",
    "BadLine",
    "Limits",
    "PlausibilityLimits",
    "ReadReport",
    "check_limits",
    "finite_estimates",
    "iter_records",
    "open_text",
    "parse_record",
    "read_log",
    "record_line",
    "record_to_json",
    "write_log",
    "write_records",
]

MAX_LATE_S = 1.0
HOLD_RECORDS = 3
HOLD_LINES = 256
KEEP_BAD_LINES = 20
KEEP_TEXT = 120
MAX_REASON_CLASSES = 100
BACK_JUMP_RUN = 3
KEEP_WARNINGS = 10


# ---------------------------------------------------------------------------------------------
# reading


def open_text(path: str | Path, mode: str = "r") -> IO[str]:
    """Open a `.jsonl` or `.jsonl.gz` file as UTF-8 text, by its suffix (for writing; the
    reader reads bytes through `fgloc.io.sources`)."""
    path = Path(path)
    if path.suffix == ".gz":
        binary = gzip.GzipFile(path, mode + "b")
        return io.TextIOWrapper(binary, encoding="utf-8")
    return open(path, mode, encoding="utf-8")


@contextmanager
def reproducible_gz(path: Path) -> Iterator[IO[str]]:
    """`path` (a `.jsonl.gz`) open for writing UTF-8 text, its gzip header holding no time of
    writing (mtime 0): the same records write the same bytes (imports rerun, committed data
    sets). An OSError is an OutputError naming the file."""
    try:
        with (
            gzip.GzipFile(path, "wb", mtime=0) as binary,
            io.TextIOWrapper(binary, encoding="utf-8") as stream,
        ):
            yield stream
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err}") from err


@dataclass
class BadLine:
    """One skipped line: where, why, and the start of its text."""

    line_no: int
    reason: str
    text: str


@dataclass
class ReadReport:
    """What a reader skipped: counts by reason and the first few lines in full (by line).

    `records + bad + blank == lines` once the reader is done."""

    source: str = "<stream>"
    lines: int = 0
    records: int = 0
    bad: int = 0
    late_used: int = 0
    blank: int = 0
    by_reason: Counter[str] = field(default_factory=Counter)
    first_bad: list[BadLine] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # the first `KEEP_WARNINGS`
    more_warnings: int = 0
    geo: GeoFrame = field(default_factory=GeoFrame)  # where geo records are placed in ENU

    def warn(self, text: str) -> None:
        if len(self.warnings) < KEEP_WARNINGS:
            self.warnings.append(text)
        else:
            self.more_warnings += 1

    def add_bad(self, line_no: int, reason: str, text: str) -> None:
        self.bad += 1
        kind = _reason_class(reason)
        if kind not in self.by_reason and len(self.by_reason) >= MAX_REASON_CLASSES:
            kind = Skip.OTHER.value
        self.by_reason[kind] += 1
        if len(self.first_bad) < KEEP_BAD_LINES or line_no < self.first_bad[-1].line_no:
            bisect.insort(self.first_bad, BadLine(line_no, reason, text[:KEEP_TEXT]), key=_line)
            del self.first_bad[KEEP_BAD_LINES:]

    def summary(self, show: int = 5) -> str:
        """A few lines for a person: totals, counts by reason, the first bad lines."""
        head = (
            f"{self.source}: {self.records} records from {self.lines} lines, "
            f"{self.bad} bad lines skipped, {self.late_used} late records used"
        )
        rows = [head]
        rows += [f"  {count:6d} x {reason}" for reason, count in self.by_reason.most_common()]
        rows += [f"  line {b.line_no}: {b.reason}" for b in self.first_bad[:show]]
        rows += [f"  warning: {w}" for w in self.warnings]
        if self.more_warnings:
            rows.append(f"  warning: {self.more_warnings} more such warnings")
        return "\n".join(rows)


def _line(bad: BadLine) -> int:
    return bad.line_no


_REASON_END = re.compile(r" \(|: got|: (?=[-+\d])")


def _reason_class(reason: str) -> str:
    """The part of a reason that names its kind, without the values, for counting."""
    return _REASON_END.split(reason, maxsplit=1)[0]


@dataclass
class _Entry:
    """A parsed line on its way through the time-order rule."""

    line_no: int
    record: Record
    text: str
    t: float | None


@dataclass
class _Jump:
    """A record ahead of the clock by more than the lateness bound, and what came after it."""

    entry: _Entry
    t: float
    held: list[_Entry] = field(default_factory=list)
    stayed: list[float] = field(default_factory=list)  # timed records behind it, in a row


@dataclass
class _BackJump:
    """A run of timed records in a row that were all out of order."""

    line_no: int
    back_s: float
    lines: int = 1


class _TimeOrder:
    """The time-order rule of the module docstring: takes parsed lines in file order, gives
    back the records that pass in the same order, and hands the others to `bad`."""

    def __init__(
        self, max_late_s: float, bad: Callable[[int, str, str], None], report: ReadReport
    ) -> None:
        self.max_late_s, self.clock = max_late_s, -math.inf
        self._bad, self._report = bad, report
        self._jump: _Jump | None = None
        self._queue: deque[_Entry] = deque()  # held entries go back here once decided
        self._out: list[Record] = []
        self._back: _BackJump | None = None

    def push(self, entry: _Entry) -> list[Record]:
        """The records released by this line (none while a jump is held)."""
        self._queue.append(entry)
        return self._drain()

    def finish(self) -> list[Record]:
        """Decide what is still held, at the end of the log."""
        out: list[Record] = []
        while self._jump is not None:
            self._decide(confirmed=not self._jump.stayed)
            out += self._drain()
        self._end_back_jump()
        return out

    def _drain(self) -> list[Record]:
        while self._queue:
            entry = self._queue.popleft()
            if self._jump is None:
                self._judge(entry)
            else:
                self._watch(self._jump, entry)
        out, self._out = self._out, []
        return out

    def _judge(self, entry: _Entry) -> None:
        t = entry.t
        if t is not None and t > self.clock + self.max_late_s:
            self._jump = _Jump(entry, t)
        elif t is not None and t < self.clock - self.max_late_s:
            late = f"{self.clock - t:.3f} s late"
            self._bad(entry.line_no, f"{out_of_order(self.max_late_s)} ({late})", entry.text)
            if self._back is None:
                self._back = _BackJump(entry.line_no, self.clock - t)
            else:
                self._back.lines += 1
        else:
            if t is not None:
                self._end_back_jump()
                self._report.late_used += t < self.clock
                self.clock = max(self.clock, t)
            self._out.append(entry.record)

    def _end_back_jump(self) -> None:
        """A run of out-of-order records has ended: warn if it was long enough to matter."""
        back, self._back = self._back, None
        if back is not None and back.lines >= BACK_JUMP_RUN:
            self._report.warn(
                f"time jumps back {back.back_s:.3f} s at line {back.line_no}: {back.lines} "
                "lines from there dropped as out of order (a clock reset, or logs joined?)"
            )

    def _watch(self, jump: _Jump, entry: _Entry) -> None:
        jump.held.append(entry)
        if entry.t is not None:
            if entry.t >= jump.t - self.max_late_s:
                self._decide(confirmed=True)
                return
            jump.stayed.append(entry.t)
        if len(jump.stayed) >= HOLD_RECORDS:
            self._decide(confirmed=False)
        elif len(jump.held) >= HOLD_LINES:
            self._decide(confirmed=not jump.stayed)

    def _decide(self, confirmed: bool) -> None:
        jump, self._jump = self._jump, None
        assert jump is not None
        if confirmed:
            self._end_back_jump()
            self.clock = jump.t
            self._out.append(jump.entry.record)
        else:
            ahead = jump.t - max(self.clock, *jump.stayed)
            reason = f"{Skip.FROM_FUTURE}: {ahead:.3f} s ahead of the log's clock"
            self._bad(jump.entry.line_no, reason, jump.entry.text)
        self._queue.extendleft(reversed(jump.held))


def iter_records(
    lines: Iterable[bytes | str | LineFault],
    report: ReadReport,
    strict: bool = False,
    max_late_s: float = MAX_LATE_S,
    limits: PlausibilityLimits = DEFAULT_LIMITS,
) -> Iterator[Record]:
    """Yield the good records of a stream of lines in file order, filling `report` with the rest.

    Lines are `bytes` (decoded here, one at a time), `str`, or a source's `LineFault`s; never
    raises on their content except, when `strict`, LogFormatError for the first bad line.
    `limits` are the physical bands of `check_limits` (a config's `limits` section).
    """

    def bad(line_no: int, reason: str, text: str) -> None:
        if strict:
            raise LogFormatError(report.source, line_no, reason)
        report.add_bad(line_no, reason, text)

    order = _TimeOrder(max_late_s, bad, report)
    for line_no, line in enumerate(lines, start=1):
        report.lines = line_no
        entry = _parse_line(line, line_no, bad, report, limits)
        if entry is not None:
            released = order.push(entry)
            report.records += len(released)
            yield from released
    released = order.finish()
    report.records += len(released)
    yield from released


def _parse_line(
    line: bytes | str | LineFault,
    line_no: int,
    bad: Callable[[int, str, str], None],
    report: ReadReport,
    limits: PlausibilityLimits,
) -> _Entry | None:
    """The parsed line, or None for a blank line or a bad one (handed to `bad`)."""
    try:
        text = _line_text(line, first=line_no == 1)
        if not text:
            report.blank += 1
            return None
        parsed = parse_record(_decode(text), limits)
        record = report.geo.localize(parsed)
        if record is not parsed:  # a geo record, now in ENU: the ENU bands hold for it too
            check_limits(record, limits)
    except RecordError as err:
        bad(line_no, str(err), _preview(line))
        return None
    return _Entry(line_no, record, text[:KEEP_TEXT], record_time(record))


def _line_text(line: bytes | str | LineFault, first: bool) -> str:
    """The text of one line, stripped; a line that is not text raises RecordError.

    Length is counted in bytes for bytes lines and in characters for str lines, without the
    newline; the first line may start with a UTF-8 byte order mark."""
    if isinstance(line, LineFault):
        raise RecordError(line.reason)
    if isinstance(line, bytes):
        _check_length(len(line) - line.endswith(b"\n"))
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as err:
            byte = line[err.start]
            raise RecordError(
                f"{Skip.NOT_UTF8} (byte 0x{byte:02x} at column {err.start + 1})"
            ) from err
    else:
        _check_length(len(line) - line.endswith("\n"))
    return (line.removeprefix("\ufeff") if first else line).strip()


def _check_length(length: int) -> None:
    if length > MAX_LINE_BYTES:
        raise RecordError(Skip.TOO_LONG.value)


def _preview(line: bytes | str | LineFault) -> str:
    raw = line.head if isinstance(line, LineFault) else line[:KEEP_TEXT]
    return raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw


def _decode(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise RecordError(f"{Skip.NOT_JSON} ({err.msg})") from err
    except RecursionError as err:
        raise RecordError(f"{Skip.NOT_JSON} (nested too deep)") from err
    except ValueError as err:  # an integer literal beyond Python's 4300-digit conversion limit
        raise RecordError(f"{Skip.NOT_JSON} (an integer literal too long)") from err


def read_log(
    path: str | Path, strict: bool = False, limits: PlausibilityLimits = DEFAULT_LIMITS
) -> tuple[list[Record], ReadReport]:
    """Read a whole log file: its good records in file order and the report of what was skipped.

    Raises LogFormatError only for a file that cannot be opened, or in strict mode."""
    report = ReadReport(source=str(path))
    lines = FileSource(Path(path)).lines()
    records = list(iter_records(lines, report, strict=strict, limits=limits))
    return records, report


def write_log(path: str | Path, records: Iterable[Record]) -> int:
    """Write records as JSON Lines (gzip if the name ends in .gz); returns how many were written."""
    with open_text(path, "w") as stream:
        return write_records(stream, records)


def write_records(stream: IO[str], records: Iterable[Record]) -> int:
    """Write records to an open text stream, one JSON object per line."""
    count = 0
    for record in records:
        stream.write(record_line(record))
        count += 1
    return count
