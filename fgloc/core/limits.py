"""The log reader's plausibility limits: one band per kind of value (docs/safety.md), shared
by the reader (`fgloc.io.logformat`), the device decoders and the configuration
(`fgloc.core.config`), and `check_limits`, which holds a record to them. Finite values no
sensor produces are bad lines, not estimator input; which band a field lies in is part of the
record's definition (`fgloc.core.records.spec`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol

from fgloc.core.errors import RecordError
from fgloc.core.reasons import implausible, implausible_sigma
from fgloc.core.records import RECORD_TYPES, TYPE_NAMES, Anchor, Band, GeoAnchor, Record


@dataclass(frozen=True)
class Limits:
    """The reader's documented defaults (docs/safety.md): generous for every real and
    simulated data set fgloc knows (the longest range in them is 150 m, the farthest anchor
    3.7 km from the origin, the smallest sigma 1 mm, the longest TWR interval 18 ms)."""

    max_range_m: float = 1e4  # range, peer range, |tdoa|, candidate range_est
    max_coord_m: float = 1e5  # |x|, |y| of a position (anchor, fix, truth...), odometry delta
    max_height_m: float = 1e4  # |z| of a position, an altitude, a region's z_min / z_max
    min_sigma_m: float = 1e-4  # every sigma in metres (an anchor's may also be 0: exact)
    max_sigma_m: float = 1e4
    min_sigma_rad: float = 1e-6  # sigma_angle, an attitude's sigma, odometry sigma_yaw
    max_sigma_rad: float = 10.0
    max_angle_rad: float = 2 * math.pi  # azimuth, elevation, roll, pitch, yaw, dyaw (measured)
    max_interval_s: float = 1.0  # twr_overheard ra, da, rb, db, rt1, rt2
    max_abs_rx_dbm: float = 1000.0


DEFAULT_LIMITS = Limits()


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
        if value is None or (
            band == "sigma_m" and value == 0 and isinstance(record, Anchor | GeoAnchor)
        ):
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
                f"{implausible_sigma(kind, name, band)} "
                f"({value:g} {unit}, band {low:g} to {high:g})"
            )
        return
    knob, unit = _BAND_KNOBS[band]
    limit = getattr(limits, knob)
    if abs(value) > limit:
        raise RecordError(f"{implausible(kind, name, knob)} (|{value:g}| > {limit:g}{unit})")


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
