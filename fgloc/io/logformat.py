"""Reader and writer of the fgloc measurement log format (v1): JSON Lines, plain or gzip.

The reader is total: for any bytes, every non-blank line becomes a record or a bad line that is
counted by reason and reported with its true line number (the first few in full); nothing else
comes out of it. `strict=True` turns the first bad line into a `LogFormatError`. A line is bad
when it is not UTF-8, longer than 1 MiB, not a JSON object (or nested too deep, or holding an
integer literal too long to convert), not a known record, a field is missing, of the wrong type
or out of range (times must lie within ±1e12 s), beyond a physical plausibility limit (`Limits`
below: a range of 4.3e6 m, a sigma of 1e200), or it breaks the time order below. A gzip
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
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import IO, Any, Protocol

from fgloc.core.errors import LogFormatError, RecordError
from fgloc.core.limits import DEFAULT_LIMITS
from fgloc.core.records import (
    RECORD_TYPES,
    TYPE_NAMES,
    Anchor,
    Band,
    Check,
    Estimate,
    Odometry,
    Record,
    Region,
    record_time,
)
from fgloc.io.sources import MAX_LINE_BYTES, FileSource, LineFault

MAX_LATE_S = 1.0
MAX_ABS_TIME_S = 1e12  # about 31,700 years either side of any epoch
HOLD_RECORDS = 3
HOLD_LINES = 256
KEEP_BAD_LINES = 20
KEEP_TEXT = 120
MAX_REASON_CLASSES = 100
BACK_JUMP_RUN = 3
KEEP_WARNINGS = 10

# ---------------------------------------------------------------------------------------------
# field checkers: each takes the raw JSON value and returns the typed value or raises RecordError


def _show(value: Any) -> str:
    """A value for a message: ASCII only (printable anywhere) and short."""
    text = ascii(value) if isinstance(value, str) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordError(f"field '{name}' must be a number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError as err:
        raise RecordError(f"field '{name}' is too large (an integer beyond float range)") from err
    if not math.isfinite(out):
        raise RecordError(f"field '{name}' is not finite ({out})")
    return out


def _time(value: Any, name: str) -> float:
    out = _number(value, name)
    if abs(out) > MAX_ABS_TIME_S:
        limit = f"|{name}| must be <= {MAX_ABS_TIME_S:g} s"
        raise RecordError(f"field '{name}' is out of range ({limit}, got {out:g})")
    return out


def _nonneg(value: Any, name: str) -> float:
    out = _number(value, name)
    if out < 0:
        raise RecordError(f"field '{name}' is negative ({out})")
    return out


def _positive(value: Any, name: str) -> float:
    out = _number(value, name)
    if out <= 0:
        raise RecordError(f"field '{name}' must be > 0 ({out})")
    return out


def _node_id(value: Any, name: str) -> str:
    if not isinstance(value, str) or not value:
        raise RecordError(f"field '{name}' must be a non-empty string ID")
    if not value.isascii():
        try:
            value.encode("utf-8")
        except UnicodeEncodeError as err:
            raise RecordError(f"field '{name}' is not valid Unicode (a lone surrogate)") from err
    return value


def _vec3(value: Any, name: str) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise RecordError(f"field '{name}' must be a list of 3 numbers")
    x, y, z = (_number(v, name) for v in value)
    return (x, y, z)


def _sigma_scalar_or_vec3(value: Any, name: str) -> float | tuple[float, float, float]:
    if isinstance(value, list | tuple):
        vec = _vec3(value, name)
        if min(vec) <= 0:
            raise RecordError(f"field '{name}' must be > 0 in every axis")
        return vec
    return _positive(value, name)


def _mat3(value: Any, name: str) -> tuple[tuple[float, float, float], ...]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise RecordError(f"field '{name}' must be a 3x3 nested list")
    return tuple(_vec3(row, name) for row in value)


def _boolean(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise RecordError(f"field '{name}' must be true or false")
    return value


MAX_REGION_VERTICES = 256
MAX_REGION_COORD_M = 1e7  # a local ENU frame: 10,000 km either way
MIN_REGION_AREA_M2 = 1e-6


def _polygon(value: Any, name: str) -> tuple[tuple[float, float], ...]:
    """A simple polygon: 3 to `MAX_REGION_VERTICES` [x, y] vertices within the frame's
    bound, a non-zero area, no edge crossing another (either winding; not closed by
    repeating the first vertex)."""
    if not isinstance(value, list | tuple) or not 3 <= len(value) <= MAX_REGION_VERTICES:
        raise RecordError(
            f"field '{name}' must be a list of 3 to {MAX_REGION_VERTICES} [x, y] vertices"
        )
    points = []
    for vertex in value:
        if not isinstance(vertex, list | tuple) or len(vertex) != 2:
            raise RecordError(f"field '{name}': every vertex must be [x, y]")
        x, y = (_number(v, name) for v in vertex)
        if max(abs(x), abs(y)) > MAX_REGION_COORD_M:
            raise RecordError(f"field '{name}': a vertex is beyond {MAX_REGION_COORD_M:g} m")
        points.append((x, y))
    area = 0.5 * sum(
        a[0] * b[1] - b[0] * a[1] for a, b in zip(points, points[1:] + points[:1], strict=True)
    )
    if abs(area) < MIN_REGION_AREA_M2:
        raise RecordError(f"field '{name}' encloses no area (degenerate polygon)")
    if _self_intersecting(points):
        raise RecordError(f"field '{name}' is self-intersecting (edges cross)")
    return tuple(points)


def _self_intersecting(points: list[tuple[float, float]]) -> bool:
    """Two edges that are not neighbours touch or cross (a repeated vertex counts)."""
    n = len(points)
    edges = [(points[i], points[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            if _segments_touch(*edges[i], *edges[j]):
                return True
    return False


def _segments_touch(
    p: tuple[float, float], q: tuple[float, float], r: tuple[float, float], s: tuple[float, float]
) -> bool:
    def orient(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def within(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> bool:
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(
            a[1], b[1]
        )

    d1, d2, d3, d4 = orient(r, s, p), orient(r, s, q), orient(p, q, r), orient(p, q, s)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 < 0 and d3 * d4 < 0:
        return True
    return any(
        d == 0 and within(a, b, c)
        for d, a, b, c in ((d1, r, s, p), (d2, r, s, q), (d3, p, q, r), (d4, p, q, s))
    )


def _node_ids(value: Any, name: str) -> tuple[str, ...] | None:
    """A non-empty list of node IDs, or the string "all" (every node: as if absent)."""
    if value == "all":
        return None
    if not isinstance(value, list | tuple) or not value:
        raise RecordError(f"field '{name}' must be a non-empty list of node IDs or \"all\"")
    return tuple(_node_id(v, name) for v in value)


Checker = Callable[[Any, str], Any]
CHECKERS: dict[Check, Checker] = {
    "time": _time,
    "node": _node_id,
    "number": _number,
    "nonneg": _nonneg,
    "positive": _positive,
    "vec3": _vec3,
    "sigma3": _sigma_scalar_or_vec3,
    "mat3": _mat3,
    "boolean": _boolean,
    "polygon": _polygon,
    "node_ids": _node_ids,
}


def _schema_of(cls: type) -> list[tuple[str, Checker, bool]]:
    """(field name, checker, required) of a record type's logged fields, in their order."""
    return [
        (f.name, CHECKERS[f.metadata["check"]], f.default is MISSING)
        for f in fields(cls)
        if "check" in f.metadata
    ]


# type name -> its fields, derived from the records (`fgloc.core.records.spec`); a `None`
# value of an optional field means absent
SCHEMA: dict[str, list[tuple[str, Checker, bool]]] = {
    name: _schema_of(cls) for name, cls in RECORD_TYPES.items()
}
_KNOWN = {kind: {name for name, _, _ in table} | {"type"} for kind, table in SCHEMA.items()}

# ---------------------------------------------------------------------------------------------
# physical plausibility: finite values no sensor produces are bad lines, not estimator input


class PlausibilityLimits(Protocol):
    """The bands a record's values must lie in (the config's `limits` section has them all)."""

    @property
    def max_range_m(self) -> float: ...
    @property
    def max_coord_m(self) -> float: ...
    @property
    def max_height_m(self) -> float: ...
    @property
    def min_sigma_m(self) -> float: ...
    @property
    def max_sigma_m(self) -> float: ...
    @property
    def min_sigma_rad(self) -> float: ...
    @property
    def max_sigma_rad(self) -> float: ...
    @property
    def max_angle_rad(self) -> float: ...
    @property
    def max_interval_s(self) -> float: ...
    @property
    def max_abs_rx_dbm(self) -> float: ...


def _bands_of(cls: type) -> list[tuple[str, Band]]:
    """(field, band) of a record type's checked fields."""
    return [(f.name, f.metadata["band"]) for f in fields(cls) if f.metadata.get("band")]


_TYPE_BANDS = {cls: _bands_of(cls) for cls in RECORD_TYPES.values()}


def check_limits(record: Record, limits: PlausibilityLimits = DEFAULT_LIMITS) -> None:
    """Raise RecordError if a value of `record` lies outside its physical band (`Limits`).

    The reader calls it on every record; a source that builds records itself (a device
    decoder) can call it too."""
    for name, band in _TYPE_BANDS[type(record)]:
        value = getattr(record, name)
        if value is None or (band == "sigma_m" and value == 0 and isinstance(record, Anchor)):
            continue  # absent, or an exact anchor
        values = value if isinstance(value, tuple) else (value,)
        for axis, v in enumerate(values):
            _check_band(TYPE_NAMES[type(record)], name, band, v, axis, limits)


def _check_band(
    kind: str, name: str, band: str, value: float, axis: int, limits: PlausibilityLimits
) -> None:
    if band == "position":
        band = "height" if axis == 2 else "coord"
    if band in _SIGMA_KNOBS:
        low_knob, high_knob, unit = _SIGMA_KNOBS[band]
        low, high = getattr(limits, low_knob), getattr(limits, high_knob)
        if not low <= value <= high:
            raise RecordError(
                f"implausible {kind}: field '{name}' outside limits.min_{band}..max_{band} "
                f"({value:g} {unit}, band {low:g} to {high:g})"
            )
        return
    knob, unit = _BAND_KNOBS[band]
    limit = getattr(limits, knob)
    if abs(value) > limit:
        raise RecordError(
            f"implausible {kind}: field '{name}' beyond limits.{knob} "
            f"(|{value:g}| > {limit:g}{unit})"
        )


_SIGMA_KNOBS = {
    "sigma_m": ("min_sigma_m", "max_sigma_m", "m"),
    "sigma_rad": ("min_sigma_rad", "max_sigma_rad", "rad"),
}
_BAND_KNOBS: dict[str, tuple[str, str]] = {
    "range": ("max_range_m", " m"),
    "coord": ("max_coord_m", " m"),
    "height": ("max_height_m", " m"),
    "angle": ("max_angle_rad", " rad"),
    "interval": ("max_interval_s", " s"),
    "rx": ("max_abs_rx_dbm", " dBm"),
}


def parse_record(obj: Any, limits: PlausibilityLimits = DEFAULT_LIMITS) -> Record:
    """Turn one decoded JSON object into its typed record; raises RecordError saying why not."""
    if not isinstance(obj, dict):
        raise RecordError("line is not a JSON object")
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise RecordError("missing 'type' string")
    if kind not in SCHEMA:
        raise RecordError(f"unknown type {_show(kind)}")
    values: dict[str, Any] = {}
    for name, check, required in SCHEMA[kind]:
        raw = obj.get(name)
        if raw is None:
            if required:
                raise RecordError(f"{kind}: missing field '{name}'")
            continue
        checked = check(raw, name)
        if checked is not None:
            values[name] = checked
    known = _KNOWN[kind]
    extra = {k: v for k, v in obj.items() if k not in known}
    if extra:
        values["extra"] = extra
    record: Record = RECORD_TYPES[kind](**values)
    _check_semantics(record)
    check_limits(record, limits)
    return record


def _check_semantics(record: Record) -> None:
    a, b = getattr(record, "a", None), getattr(record, "b", None)
    if a is not None and a == b:
        raise RecordError(f"'a' and 'b' are the same node ({_show(a)})")
    if isinstance(record, Odometry) and record.t < record.t0:
        raise RecordError(f"odometry: 't' is before 't0' (by {record.t0 - record.t:.6g} s)")
    z_min, z_max = getattr(record, "z_min", None), getattr(record, "z_max", None)
    if isinstance(record, Region) and z_min is not None and z_max is not None and z_min > z_max:
        raise RecordError(f"region: 'z_min' {z_min:g} is above 'z_max' {z_max:g}")


def record_to_json(record: Record) -> dict[str, Any]:
    """The JSON object of a record: its type first, absent optional fields left out.

    An estimate never carries a NaN or an infinity into JSON (which has neither): a non-finite
    covariance, velocity or angle is left out, and a non-finite time or position raises
    RecordError (`finite_estimates` drops such estimates before they are written)."""
    out: dict[str, Any] = {"type": TYPE_NAMES[type(record)]}
    estimate = record if isinstance(record, Estimate) else None
    for f in fields(record):
        if f.name == "extra":
            continue
        value = getattr(record, f.name)
        if value is None:
            continue
        if estimate is not None and not _all_finite(value):
            if f.name in ("t", "xyz"):
                raise RecordError(f"estimate of {_show(estimate.id)}: non-finite '{f.name}'")
            continue
        out[f.name] = _to_json_value(value)
    out.update(record.extra)
    return out


def _all_finite(value: Any) -> bool:
    if isinstance(value, tuple):
        return all(_all_finite(v) for v in value)
    return not isinstance(value, float) or math.isfinite(value)


def finite_estimates(estimates: Sequence[Estimate]) -> tuple[list[Estimate], int]:
    """The estimates whose time and position are finite, and how many were not (a solver
    that diverged); only those can be written."""
    kept = [e for e in estimates if math.isfinite(e.t) and _all_finite(e.xyz)]
    return kept, len(estimates) - len(kept)


def record_line(record: Record) -> str:
    """One record as one line of the log format: compact JSON, never NaN or Infinity (a
    non-finite value in the `extra` fields raises RecordError too)."""
    try:
        return json.dumps(record_to_json(record), separators=(",", ":"), allow_nan=False) + "\n"
    except ValueError as err:
        raise RecordError(f"{TYPE_NAMES[type(record)]}: a non-finite value ({err})") from err


def _to_json_value(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_to_json_value(v) for v in value]
    return value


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

    def warn(self, text: str) -> None:
        if len(self.warnings) < KEEP_WARNINGS:
            self.warnings.append(text)
        else:
            self.more_warnings += 1

    def add_bad(self, line_no: int, reason: str, text: str) -> None:
        self.bad += 1
        kind = _reason_class(reason)
        if kind not in self.by_reason and len(self.by_reason) >= MAX_REASON_CLASSES:
            kind = "other reasons"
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
            self._bad(
                entry.line_no,
                f"out of order by more than {self.max_late_s:g} s ({late})",
                entry.text,
            )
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
            reason = f"from the future: {ahead:.3f} s ahead of the log's clock"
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
        record = parse_record(_decode(text), limits)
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
            raise RecordError(f"not UTF-8 (byte 0x{byte:02x} at column {err.start + 1})") from err
    else:
        _check_length(len(line) - line.endswith("\n"))
    return (line.removeprefix("\ufeff") if first else line).strip()


def _check_length(length: int) -> None:
    if length > MAX_LINE_BYTES:
        raise RecordError(f"line longer than {MAX_LINE_BYTES} bytes")


def _preview(line: bytes | str | LineFault) -> str:
    raw = line.head if isinstance(line, LineFault) else line[:KEEP_TEXT]
    return raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw


def _decode(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise RecordError(f"not valid JSON ({err.msg})") from err
    except RecursionError as err:
        raise RecordError("not valid JSON (nested too deep)") from err
    except ValueError as err:  # an integer literal beyond Python's 4300-digit conversion limit
        raise RecordError("not valid JSON (an integer literal too long)") from err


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
