"""Typed records of the fgloc measurement log format (v1), one frozen dataclass per record type.

Frames and units follow `log-format.md`: metres in a local ENU world frame, seconds, radians.
Fields a record carries that v1 does not name are kept in `extra` so that a log round-trips.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


def _extra() -> dict[str, Any]:
    return {}


@dataclass(frozen=True, slots=True)
class Anchor:
    """A static node at a surveyed position; sigma 0 or None means exact."""

    id: str
    xyz: Vec3
    sigma: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Fix:
    """An absolute position observation of node `id` at time `t` (GPS, RTK, a camera)."""

    t: float
    id: str
    xyz: Vec3
    sigma: float | Vec3
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Altitude:
    """An observation of the height (world z) of node `id` alone."""

    t: float
    id: str
    z: float
    sigma: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Range:
    """A two-way-ranging distance between nodes `a` and `b` at time `t`."""

    t: float
    a: str
    b: str
    range: float
    sigma: float | None = None
    rx_dbm: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Peer:
    """Node `a` measured node `b`: a distance and, where present, angles in `a`'s body frame."""

    t: float
    a: str
    b: str
    range: float
    azimuth: float | None = None
    elevation: float | None = None
    sigma_range: float | None = None
    sigma_angle: float | None = None
    rx_dbm: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Attitude:
    """A node's own IMU tilt (and heading where it has one)."""

    t: float
    id: str
    roll: float
    pitch: float
    yaw: float | None = None
    sigma: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Odometry:
    """A node's own motion from `t0` to `t`: `delta` in its body frame at `t0`, and yaw change."""

    t0: float
    t: float
    id: str
    delta: Vec3
    dyaw: float | None = None
    sigma: float | Vec3 | None = None  # of `delta`: one for all three components, or one each
    sigma_yaw: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Tdoa:
    """Time difference of arrival at `tag`, in metres: |p_b - p_tag| - |p_a - p_tag|."""

    t: float
    tag: str
    a: str
    b: str
    tdoa: float
    sigma: float | None = None
    rx_dbm: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class TwrOverheard:
    """One TWR exchange between anchors `a` (initiator) and `b`, overheard by `tag` (seconds)."""

    t: float
    tag: str
    a: str
    b: str
    ra: float
    da: float
    rb: float
    db: float
    rt1: float
    rt2: float
    rx_dbm: float | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class CameraTrack:
    """One detection of a person by `camera` at `t`: world position `xyz` (m) of the tracked
    point, on the camera's own `track` (a camera-local ID, not a node ID).

    An extension of v1 (the input of virtual anchors): a track says nothing about which node,
    if any, the person carries; `fgloc.systems.locate3d.virtual` registers tracks to nodes. `sigma`
    (m, per axis) defaults to `CAMERA_SIGMA_M`.
    """

    t: float
    camera: str
    track: str
    xyz: Vec3
    sigma: float | None = None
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
    (`fgloc.systems.trackio.region`); it is never a factor in the graph.
    """

    polygon: tuple[tuple[float, float], ...]
    inside: bool
    id: str | None = None
    z_min: float | None = None
    z_max: float | None = None
    applies_to: tuple[str, ...] | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Candidate:
    """A link that could be measured (input of edge planning)."""

    a: str
    b: str
    range_est: float | None = None
    los: bool | None = None
    angle_ok: bool | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Measure:
    """A link a plan chooses to measure next (output of edge planning)."""

    a: str
    b: str
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Truth:
    """Where node `id` really was at `t` (ground-truth files only).

    `group` is an optional extension naming the node's class for evaluation
    (for example `hop1-static`, `hop1-walking`, `hop2-static`, `uav`).
    """

    t: float
    id: str
    xyz: Vec3
    yaw: float | None = None
    group: str | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


@dataclass(frozen=True, slots=True)
class Estimate:
    """The estimate of node `id` at `t`: position, 3x3 covariance (m^2), velocity (m/s)."""

    t: float
    id: str
    xyz: Vec3
    cov: Mat3 | None = None
    vel: Vec3 | None = None
    yaw: float | None = None
    rpy: Vec3 | None = None
    extra: dict[str, Any] = field(default_factory=_extra, compare=False)


MeasurementRecord = Fix | Altitude | Range | Peer | Attitude | Odometry | Tdoa | TwrOverheard
Record = (
    Anchor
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
    | Candidate
    | Measure
    | Truth
    | Estimate
)

RECORD_TYPES: dict[str, type] = {
    "anchor": Anchor,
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
