"""The log format's fields as the reader checks them: one checker per kind of field
(`fgloc.core.records.Check`), the table of every record type's fields derived from the
record dataclasses (`SCHEMA`), and the conversion of one JSON object to its record and back.

Every message of a `RecordError` raised here is the reason the reader reports for a bad line
(`log-format.md`)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import MISSING, fields
from typing import Any

from fgloc.core.errors import RecordError
from fgloc.core.limits import DEFAULT_LIMITS, PlausibilityLimits, check_limits
from fgloc.core.reasons import Skip, missing_field
from fgloc.core.records import (
    RECORD_TYPES,
    TYPE_NAMES,
    Check,
    Estimate,
    Odometry,
    Record,
    Region,
)

MAX_ABS_TIME_S = 1e12  # about 31,700 years either side of any epoch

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


LLA_HEIGHT_M = 1e5  # an ellipsoidal height beyond this is not a place fgloc tracks


def _lla(value: Any, name: str) -> tuple[float, float, float]:
    """Latitude in [-90, 90] and longitude in [-180, 180] degrees, height within 100 km."""
    lat, lon, h = _vec3(value, name)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and abs(h) <= LLA_HEIGHT_M):
        raise RecordError(
            f"'{name}' {_show(value)} is not WGS84 [latitude -90..90, longitude -180..180 "
            f"degrees, height within {LLA_HEIGHT_M:g} m]"
        )
    return lat, lon, h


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
    "lla": _lla,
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


def parse_record(obj: Any, limits: PlausibilityLimits = DEFAULT_LIMITS) -> Record:
    """Turn one decoded JSON object into its typed record; raises RecordError saying why not."""
    if not isinstance(obj, dict):
        raise RecordError(Skip.NOT_OBJECT.value)
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise RecordError(Skip.NO_TYPE.value)
    if kind not in SCHEMA:
        raise RecordError(f"unknown type {_show(kind)}")
    values: dict[str, Any] = {}
    for name, check, required in SCHEMA[kind]:
        raw = obj.get(name)
        if raw is None:
            if required:
                raise RecordError(missing_field(kind, name))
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
        raise RecordError(f"{Skip.SAME_NODE} ({_show(a)})")
    if isinstance(record, Odometry) and record.t < record.t0:
        raise RecordError(f"{Skip.ODOMETRY_BACKWARDS} (by {record.t0 - record.t:.6g} s)")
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
