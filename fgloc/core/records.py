"""Typed records of the fgloc measurement log format (v1), one frozen dataclass per record type.

Frames and units follow `log-format.md`: metres in a local ENU world frame, seconds, radians.
Fields a record carries that v1 does not name are kept in `extra` so that a log round-trips.
These dataclasses are the one definition of the format's fields: each field says (`spec`) how
the reader checks it, its unit and its plausibility band, and the reader's table
(`fgloc.io.schema.SCHEMA`) and band checks (`fgloc.core.limits`) are derived from them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any, Literal

import numpy as np

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

# How the log reader checks a field's JSON value (`fgloc.io.schema` has one checker per kind)
Check = Literal[
    "time",  # a number within ±1e12 s
    "node",  # a non-empty string ID
    "number",
    "nonneg",
    "positive",
    "vec3",
    "sigma3",  # a positive number, or 3 of them (one per axis)
    "mat3",
    "boolean",
    "polygon",  # [x, y] vertices of a simple polygon
    "node_ids",  # a list of IDs, or "all"
    "lla",  # WGS84 latitude and longitude (degrees) and ellipsoidal height (m)
]
# Which plausibility band of `fgloc.core.limits.Limits` a field's value must lie in
# ("position": x and y within the coordinate band, z within the height band)
Band = Literal[
    "range", "position", "coord", "height", "sigma_m", "sigma_rad", "angle", "interval", "rx"
]


def spec(check: Check, band: Band | None = None, unit: str = "", optional: bool = False) -> Any:
    """A record field with what the log format says of it (`log-format.md`): how its JSON
    value is checked, the plausibility band it must lie in, its unit; an optional field
    defaults to None (absent). The reader's table (`fgloc.io.schema`) is derived from these."""
    meta = {"check": check, "band": band, "unit": unit}
    return field(default=None if optional else MISSING, metadata=meta)


def _extra() -> dict[str, Any]:
    return {}


@dataclass(frozen=True, slots=True)
class Anchor:
    """A static node at a surveyed position; sigma 0 or None means exact."""

    id: str = spec("node")
    xyz: Vec3 = spec("vec3", "position", "m")
    sigma: float | None = spec("nonneg", "sigma_m", "m", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Body:
    """Tag `tag` rides on rigid body `id` at `offset` (m) in the body's frame (x forward, y
    left, z up). One record per tag; a body has its tags' records.

    An extension of v1, untimed like an `anchor`. The smoother (`fgloc smooth`) solves a body
    as one planar pose (x, y, heading) from all its tags' ranges; the body moves at height
    `z` (m, world) where given, else at the anchors' mean height. Online, each tag is
    tracked as a node of its own.
    """

    id: str = spec("node")
    tag: str = spec("node")
    offset: Vec3 = spec("vec3", "coord", "m")
    z: float | None = spec("number", "height", "m", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Fix:
    """An absolute position observation of node `id` at time `t` (GPS, RTK, a camera)."""

    t: float = spec("time", unit="s")
    id: str = spec("node")
    xyz: Vec3 = spec("vec3", "position", "m")
    sigma: float | Vec3 = spec("sigma3", "sigma_m", "m")
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Altitude:
    """An observation of the height (world z) of node `id` alone."""

    t: float = spec("time", unit="s")
    id: str = spec("node")
    z: float = spec("number", "height", "m")
    sigma: float | None = spec("positive", "sigma_m", "m", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Range:
    """A two-way-ranging distance between nodes `a` and `b` at time `t`."""

    t: float = spec("time", unit="s")
    a: str = spec("node")
    b: str = spec("node")
    range: float = spec("nonneg", "range", "m")
    sigma: float | None = spec("positive", "sigma_m", "m", optional=True)
    rx_dbm: float | None = spec("number", "rx", "dBm", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Peer:
    """Node `a` measured node `b`: a distance and, where present, angles in `a`'s body frame."""

    t: float = spec("time", unit="s")
    a: str = spec("node")
    b: str = spec("node")
    range: float = spec("nonneg", "range", "m")
    azimuth: float | None = spec("number", "angle", "rad", optional=True)
    elevation: float | None = spec("number", "angle", "rad", optional=True)
    sigma_range: float | None = spec("positive", "sigma_m", "m", optional=True)
    sigma_angle: float | None = spec("positive", "sigma_rad", "rad", optional=True)
    rx_dbm: float | None = spec("number", "rx", "dBm", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Attitude:
    """A node's own IMU tilt (and heading where it has one)."""

    t: float = spec("time", unit="s")
    id: str = spec("node")
    roll: float = spec("number", "angle", "rad")
    pitch: float = spec("number", "angle", "rad")
    yaw: float | None = spec("number", "angle", "rad", optional=True)
    sigma: float | None = spec("positive", "sigma_rad", "rad", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Odometry:
    """A node's own motion from `t0` to `t`: `delta` in its body frame at `t0`, and yaw change."""

    t0: float = spec("time", unit="s")
    t: float = spec("time", unit="s")
    id: str = spec("node")
    delta: Vec3 = spec("vec3", "coord", "m")
    dyaw: float | None = spec("number", "angle", "rad", optional=True)
    # of `delta`: one for all three components, or one each
    sigma: float | Vec3 | None = spec("sigma3", "sigma_m", "m", optional=True)
    sigma_yaw: float | None = spec("positive", "sigma_rad", "rad", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Tdoa:
    """Time difference of arrival at `tag`, in metres: |p_b - p_tag| - |p_a - p_tag|."""

    t: float = spec("time", unit="s")
    tag: str = spec("node")
    a: str = spec("node")
    b: str = spec("node")
    tdoa: float = spec("number", "range", "m")
    sigma: float | None = spec("positive", "sigma_m", "m", optional=True)
    rx_dbm: float | None = spec("number", "rx", "dBm", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class TwrOverheard:
    """One TWR exchange between anchors `a` (initiator) and `b`, overheard by `tag` (seconds)."""

    t: float = spec("time", unit="s")
    tag: str = spec("node")
    a: str = spec("node")
    b: str = spec("node")
    ra: float = spec("nonneg", "interval", "s")
    da: float = spec("nonneg", "interval", "s")
    rb: float = spec("nonneg", "interval", "s")
    db: float = spec("nonneg", "interval", "s")
    rt1: float = spec("nonneg", "interval", "s")
    rt2: float = spec("nonneg", "interval", "s")
    rx_dbm: float | None = spec("number", "rx", "dBm", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class CameraTrack:
    """One detection of a person by `camera` at `t`: world position `xyz` (m) of the tracked
    point, on the camera's own `track` (a camera-local ID, not a node ID).

    An extension of v1 (the input of virtual anchors): a track says nothing about which node,
    if any, the person carries; `fgloc.systems.locate3d.virtual` registers tracks to nodes. `sigma`
    (m, per axis) defaults to `CAMERA_SIGMA_M`.
    """

    t: float = spec("time", unit="s")
    camera: str = spec("node")
    track: str = spec("node")
    xyz: Vec3 = spec("vec3", "position", "m")
    sigma: float | None = spec("positive", "sigma_m", "m", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


CAMERA_SIGMA_M = 0.1  # the documented default of a camera_track's sigma


@dataclass(frozen=True, slots=True)
class Region:
    """What a responder team knows of where its nodes can be: a prism, the horizontal
    `polygon` (x, y vertices in metres, ENU, either winding, not self-intersecting) between
    heights `z_min` and `z_max` (each open where absent), that the nodes are `inside` (a
    building's footprint) or outside (`inside` false: the far side of the flight line, a
    courtyard).

    An extension of v1, untimed (it holds for the whole log, like an `anchor`). It applies
    to the nodes listed in `applies_to`, or to every node that is not an anchor where that is
    absent. The tracker uses it to choose between mirror solutions at entry
    (`fgloc.systems.trackio.region`); the smoother of a node that ranges anchors only holds
    the node's heights within it (`fgloc.estimator.anchored`).
    """

    polygon: tuple[tuple[float, float], ...] = spec("polygon", unit="m")
    inside: bool = spec("boolean")
    id: str | None = spec("node", optional=True)
    z_min: float | None = spec("number", "height", "m", optional=True)
    z_max: float | None = spec("number", "height", "m", optional=True)
    applies_to: tuple[str, ...] | None = spec("node_ids", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class GeoFix:
    """A `fix` in WGS84: node `id` at latitude, longitude (degrees) and ellipsoidal height
    (m) at `t`, as a GPS receiver gives it; `sigma` (m) one, or east, north and up.

    An extension of v1: the reader turns it into a `fix` in the log's local ENU frame
    (`fgloc.io.geo`), whose origin is `--origin`, the log's `geo_origin`, or the first
    geo record's position."""

    t: float = spec("time", unit="s")
    id: str = spec("node")
    lla: Vec3 = spec("lla", unit="deg, deg, m")
    sigma: float | Vec3 = spec("sigma3", "sigma_m", "m")
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class GeoAnchor:
    """An `anchor` surveyed in WGS84 (an extension of v1, turned into an `anchor` in ENU
    by the reader); `sigma` 0 or absent: exact."""

    id: str = spec("node")
    lla: Vec3 = spec("lla", unit="deg, deg, m")
    sigma: float | None = spec("nonneg", "sigma_m", "m", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """The WGS84 point (degrees, degrees, m) that is the log's local ENU origin (an extension
    of v1, untimed). Before any geo record, it sets the frame geo records are placed in."""

    lla: Vec3 = spec("lla", unit="deg, deg, m")
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Candidate:
    """A link that could be measured (input of edge planning)."""

    a: str = spec("node")
    b: str = spec("node")
    range_est: float | None = spec("nonneg", "range", "m", optional=True)
    los: bool | None = spec("boolean", optional=True)
    angle_ok: bool | None = spec("boolean", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Measure:
    """A link a plan chooses to measure next (output of edge planning)."""

    a: str = spec("node")
    b: str = spec("node")
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


# Truth and Estimate are what fgloc wrote: their angles may be unwrapped (no angle band)


@dataclass(frozen=True, slots=True)
class Truth:
    """Where node `id` really was at `t` (ground-truth files only).

    `group` is an optional extension naming the node's class for evaluation
    (for example `hop1-static`, `hop1-walking`, `hop2-static`, `uav`).
    """

    t: float = spec("time", unit="s")
    id: str = spec("node")
    xyz: Vec3 = spec("vec3", "position", "m")
    yaw: float | None = spec("number", unit="rad", optional=True)
    group: str | None = spec("node", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Estimate:
    """The estimate of node `id` at `t`: position, 3x3 covariance (m^2), velocity (m/s)."""

    t: float = spec("time", unit="s")
    id: str = spec("node")
    xyz: Vec3 = spec("vec3", "position", "m")
    cov: Mat3 | None = spec("mat3", unit="m^2", optional=True)
    vel: Vec3 | None = spec("vec3", unit="m/s", optional=True)
    yaw: float | None = spec("number", unit="rad", optional=True)
    rpy: Vec3 | None = spec("vec3", unit="rad", optional=True)
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


MeasurementRecord = Fix | Altitude | Range | Peer | Attitude | Odometry | Tdoa | TwrOverheard
Record = (
    Anchor
    | Body
    | Fix
    | Altitude
    | Range
    | Peer
    | Attitude
    | Odometry
    | Tdoa
    | TwrOverheard
    | CameraTrack
    | Region
    | GeoFix
    | GeoAnchor
    | GeoOrigin
    | Candidate
    | Measure
    | Truth
    | Estimate
)

RECORD_TYPES: dict[str, type] = {
    "anchor": Anchor,
    "body": Body,
    "fix": Fix,
    "altitude": Altitude,
    "range": Range,
    "peer": Peer,
    "attitude": Attitude,
    "odometry": Odometry,
    "tdoa": Tdoa,
    "twr_overheard": TwrOverheard,
    "camera_track": CameraTrack,
    "region": Region,
    "geo_fix": GeoFix,
    "geo_anchor": GeoAnchor,
    "geo_origin": GeoOrigin,
    "candidate": Candidate,
    "measure": Measure,
    "truth": Truth,
    "estimate": Estimate,
}
TYPE_NAMES: dict[type, str] = {cls: name for name, cls in RECORD_TYPES.items()}


def record_time(record: Record) -> float | None:
    """The time a record refers to, or None for untimed records (anchors, planning)."""
    return getattr(record, "t", None)


def vec3(v: Sequence[float] | np.ndarray) -> Vec3:
    """Three floats, from any 3-sequence (a numpy vector)."""
    return (float(v[0]), float(v[1]), float(v[2]))


def mat3(m: Sequence[Sequence[float]] | np.ndarray) -> Mat3:
    """A 3x3 nested tuple of floats, from any 3x3 (a numpy matrix)."""
    return (vec3(m[0]), vec3(m[1]), vec3(m[2]))
