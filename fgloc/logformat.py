"""Reader and writer of the fgloc measurement log format (v1): JSON Lines, plain or gzip.

The reader never crashes on a bad line: it skips it, counts it by reason and keeps the first
few in full with their line numbers; `strict=True` turns the first bad line into a
`LogFormatError`. Records more than `max_late_s` behind the newest time seen are out of
contract and counted as bad; records up to that late are passed on.
"""

from __future__ import annotations

import gzip
import io
import json
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import IO, Any

from fgloc.errors import LogFormatError, RecordError
from fgloc.measurements import RECORD_TYPES, TYPE_NAMES, Record

MAX_LATE_S = 1.0
KEEP_BAD_LINES = 20

# ---------------------------------------------------------------------------------------------
# field checkers: each takes the raw JSON value and returns the typed value or raises RecordError


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordError(f"field '{name}' must be a number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise RecordError(f"field '{name}' is not finite ({value})")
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


Check = Callable[[Any, str], Any]
# (field name, checker, required); a `None` value of an optional field means absent
SCHEMA: dict[str, list[tuple[str, Check, bool]]] = {
    "anchor": [("id", _node_id, True), ("xyz", _vec3, True), ("sigma", _nonneg, False)],
    "fix": [
        ("t", _number, True),
        ("id", _node_id, True),
        ("xyz", _vec3, True),
        ("sigma", _sigma_scalar_or_vec3, True),
    ],
    "altitude": [
        ("t", _number, True),
        ("id", _node_id, True),
        ("z", _number, True),
        ("sigma", _positive, False),
    ],
    "range": [
        ("t", _number, True),
        ("a", _node_id, True),
        ("b", _node_id, True),
        ("range", _nonneg, True),
        ("sigma", _positive, False),
        ("rx_dbm", _number, False),
    ],
    "peer": [
        ("t", _number, True),
        ("a", _node_id, True),
        ("b", _node_id, True),
        ("range", _nonneg, True),
        ("azimuth", _number, False),
        ("elevation", _number, False),
        ("sigma_range", _positive, False),
        ("sigma_angle", _positive, False),
        ("rx_dbm", _number, False),
    ],
    "attitude": [
        ("t", _number, True),
        ("id", _node_id, True),
        ("roll", _number, True),
        ("pitch", _number, True),
        ("yaw", _number, False),
        ("sigma", _positive, False),
    ],
    "odometry": [
        ("t0", _number, True),
        ("t", _number, True),
        ("id", _node_id, True),
        ("delta", _vec3, True),
        ("dyaw", _number, False),
        ("sigma", _positive, False),
        ("sigma_yaw", _positive, False),
    ],
    "tdoa": [
        ("t", _number, True),
        ("tag", _node_id, True),
        ("a", _node_id, True),
        ("b", _node_id, True),
        ("tdoa", _number, True),
        ("sigma", _positive, False),
        ("rx_dbm", _number, False),
    ],
    "twr_overheard": [
        ("t", _number, True),
        ("tag", _node_id, True),
        ("a", _node_id, True),
        ("b", _node_id, True),
        ("ra", _nonneg, True),
        ("da", _nonneg, True),
        ("rb", _nonneg, True),
        ("db", _nonneg, True),
        ("rt1", _nonneg, True),
        ("rt2", _nonneg, True),
        ("rx_dbm", _number, False),
    ],
    "candidate": [
        ("a", _node_id, True),
        ("b", _node_id, True),
        ("range_est", _nonneg, False),
        ("los", _boolean, False),
        ("angle_ok", _boolean, False),
    ],
    "measure": [("a", _node_id, True), ("b", _node_id, True)],
    "truth": [
        ("t", _number, True),
        ("id", _node_id, True),
        ("xyz", _vec3, True),
        ("yaw", _number, False),
        ("group", _node_id, False),
    ],
    "estimate": [
        ("t", _number, True),
        ("id", _node_id, True),
        ("xyz", _vec3, True),
        ("cov", _mat3, False),
        ("vel", _vec3, False),
        ("yaw", _number, False),
        ("rpy", _vec3, False),
    ],
}


def parse_record(obj: Any) -> Record:
    """Turn one decoded JSON object into its typed record; raises RecordError saying why not."""
    if not isinstance(obj, dict):
        raise RecordError("line is not a JSON object")
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise RecordError("missing 'type' string")
    if kind not in SCHEMA:
        raise RecordError(f"unknown type '{kind}'")
    values: dict[str, Any] = {}
    for name, check, required in SCHEMA[kind]:
        raw = obj.get(name)
        if raw is None:
            if required:
                raise RecordError(f"{kind}: missing field '{name}'")
            continue
        values[name] = check(raw, name)
    known = {name for name, _, _ in SCHEMA[kind]} | {"type"}
    extra = {k: v for k, v in obj.items() if k not in known}
    if extra:
        values["extra"] = extra
    record: Record = RECORD_TYPES[kind](**values)
    _check_semantics(record)
    return record


def _check_semantics(record: Record) -> None:
    a, b = getattr(record, "a", None), getattr(record, "b", None)
    if a is not None and a == b:
        raise RecordError(f"'a' and 'b' are the same node ('{a}')")


def record_to_json(record: Record) -> dict[str, Any]:
    """The JSON object of a record: its type first, absent optional fields left out."""
    out: dict[str, Any] = {"type": TYPE_NAMES[type(record)]}
    for f in fields(record):
        if f.name == "extra":
            continue
        value = getattr(record, f.name)
        if value is None:
            continue
        out[f.name] = _to_json_value(value)
    out.update(record.extra)
    return out


def _to_json_value(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_to_json_value(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# files


def open_text(path: str | Path, mode: str = "r") -> IO[str]:
    """Open a `.jsonl` or `.jsonl.gz` file as UTF-8 text, by its suffix."""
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
    """What a reader skipped: counts by reason and the first few lines in full."""

    source: str = "<stream>"
    lines: int = 0
    records: int = 0
    bad: int = 0
    late_used: int = 0
    by_reason: Counter[str] = field(default_factory=Counter)
    first_bad: list[BadLine] = field(default_factory=list)

    def add_bad(self, line_no: int, reason: str, text: str) -> None:
        self.bad += 1
        self.by_reason[_reason_class(reason)] += 1
        if len(self.first_bad) < KEEP_BAD_LINES:
            self.first_bad.append(BadLine(line_no, reason, text[:120]))

    def summary(self, show: int = 5) -> str:
        """A few lines for a person: totals, counts by reason, the first bad lines."""
        head = (
            f"{self.source}: {self.records} records from {self.lines} lines, "
            f"{self.bad} bad lines skipped, {self.late_used} late records used"
        )
        rows = [head]
        rows += [f"  {count:6d} x {reason}" for reason, count in self.by_reason.most_common()]
        rows += [f"  line {b.line_no}: {b.reason}" for b in self.first_bad[:show]]
        return "\n".join(rows)


def _reason_class(reason: str) -> str:
    """The part of a reason that names its kind, without the values, for counting."""
    return reason.split(" (")[0].split(": got")[0]


def iter_records(
    lines: Iterable[str],
    report: ReadReport,
    strict: bool = False,
    max_late_s: float = MAX_LATE_S,
) -> Iterator[Record]:
    """Yield the good records of a stream of lines, filling `report` with what was skipped."""
    newest = -math.inf
    for line_no, line in enumerate(lines, start=1):
        report.lines = line_no
        text = line.strip()
        if not text:
            continue
        try:
            record = parse_record(_decode(text))
            t = getattr(record, "t", None)
            if t is not None:
                if t < newest - max_late_s:
                    raise RecordError(
                        f"out of order by more than {max_late_s:g} s ({newest - t:.3f} s late)"
                    )
                if t < newest:
                    report.late_used += 1
                newest = max(newest, t)
        except RecordError as err:
            if strict:
                raise LogFormatError(report.source, line_no, str(err)) from err
            report.add_bad(line_no, str(err), text)
            continue
        report.records += 1
        yield record


def _decode(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise RecordError(f"not valid JSON ({err.msg})") from err


def read_log(path: str | Path, strict: bool = False) -> tuple[list[Record], ReadReport]:
    """Read a whole log file: its good records in file order and the report of what was skipped."""
    report = ReadReport(source=str(path))
    try:
        with open_text(path) as stream:
            records = list(iter_records(stream, report, strict=strict))
    except (OSError, EOFError, UnicodeDecodeError) as err:
        if isinstance(err, FileNotFoundError):
            raise LogFormatError(str(path), 0, "no such file") from err
        raise LogFormatError(str(path), report.lines + 1, f"unreadable ({err})") from err
    return records, report


def write_log(path: str | Path, records: Iterable[Record]) -> int:
    """Write records as JSON Lines (gzip if the name ends in .gz); returns how many were written."""
    with open_text(path, "w") as stream:
        return write_records(stream, records)


def write_records(stream: IO[str], records: Iterable[Record]) -> int:
    """Write records to an open text stream, one JSON object per line."""
    count = 0
    for record in records:
        stream.write(json.dumps(record_to_json(record), separators=(",", ":")) + "\n")
        count += 1
    return count
