"""WGS84 in and out (issue 26 item 5): the log's geo records placed in its local ENU frame,
and estimates given back in WGS84.

fgloc works in a local east-north-up frame (metres). A GPS speaks latitude, longitude and
ellipsoidal height, so the log format's extension has `geo_fix`, `geo_anchor` and
`geo_origin` records ([docs/log-format.md]); the reader turns the first two into a `fix` and
an `anchor` in ENU as it reads (`GeoFrame.localize`). The frame's origin is, in this order:
`--origin LAT,LON,H`; the log's `geo_origin` record, if it comes before any geo record; the
first geo record's own position. Records already in ENU are taken to be in that frame.

The conversion is pymap3d's (`geodetic2enu`, `enu2geodetic` on the WGS84 ellipsoid), a
maintained geodesy library: exact, not a flat-earth approximation, so a site kilometres wide
is placed right. A sigma in east, north and up carries over as it is (the ENU axes).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import pymap3d

from fgloc.core.errors import ConfigError
from fgloc.core.records import (
    TYPE_NAMES,
    Altitude,
    Anchor,
    Estimate,
    Fix,
    GeoAnchor,
    GeoFix,
    GeoOrigin,
    Record,
    Vec3,
)
from fgloc.io.schema import LLA_HEIGHT_M  # an origin's height is bounded as a record's

MAX_TRACK_POINTS = 100_000  # per node in the GeoJSON: beyond, it keeps every other one


def parse_origin(text: str) -> Vec3:
    """`LAT,LON,H` (degrees, degrees, metres) as a WGS84 point; a `ConfigError` otherwise."""
    parts = [p.strip() for p in text.split(",")]
    try:
        lat, lon, h = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--origin {text!r}: LAT,LON,H in degrees, degrees and metres") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and abs(h) <= LLA_HEIGHT_M):
        raise ConfigError(
            f"--origin {text!r}: latitude -90..90, longitude -180..180, height within "
            f"{LLA_HEIGHT_M:g} m"
        )
    return (lat, lon, h)


@dataclass
class GeoFrame:
    """The log's local ENU frame on the WGS84 ellipsoid: its origin once known, where the
    origin came from, how many records were placed in it, and what the reader should say
    (ENU and geo records mixed with no declared origin; a geo_origin that came too late)."""

    origin: Vec3 | None = None
    source: str = ""
    converted: int = 0
    warnings: list[str] = field(default_factory=list)
    _enu_seen: str = ""  # the first ENU position record's type, if any
    _said: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.origin is not None and not self.source:
            self.source = "--origin"

    @property
    def declared(self) -> bool:
        """Whether the origin was given (`--origin`, a geo_origin), not taken from the data."""
        return self.source in ("--origin", "the log's geo_origin record")

    def localize(self, record: Record) -> Record:
        """A geo record as its ENU record (the frame's origin set by the first that needs
        it); any other record as it is."""
        if isinstance(record, GeoOrigin):
            if self.origin is None:
                self.origin, self.source = record.lla, "the log's geo_origin record"
            elif tuple(record.lla) != tuple(self.origin):
                self._say(
                    "late origin",
                    f"a geo_origin {list(record.lla)} after the frame was "
                    f"set (from {self.source}) is not used",
                )
            return record
        if not isinstance(record, GeoFix | GeoAnchor):
            if isinstance(record, Fix | Anchor | Altitude) and not self._enu_seen:
                self._enu_seen = TYPE_NAMES[type(record)]
                self._check_mixed()
            return record
        if self.origin is None:
            self.origin, self.source = record.lla, f"the first geo record ({record.id})"
        self._check_mixed()
        xyz = self.to_enu(record.lla)
        self.converted += 1
        extra = record.extra | {"lla": list(record.lla)}
        if isinstance(record, GeoFix):
            return Fix(record.t, record.id, xyz, record.sigma, extra)
        return Anchor(record.id, xyz, record.sigma, extra)

    def _check_mixed(self) -> None:
        if self._enu_seen and self.origin is not None and not self.declared:
            self._say(
                "mixed",
                f"{self._enu_seen} records in ENU beside geo records, and no "
                f"geo_origin or --origin: they are taken in the frame of {self.source}, "
                "which is probably not theirs",
            )

    def _say(self, key: str, text: str) -> None:
        if key not in self._said:
            self._said.add(key)
            self.warnings.append(text)

    def to_enu(self, lla: Vec3) -> Vec3:
        assert self.origin is not None
        e, n, u = pymap3d.geodetic2enu(*lla, *self.origin)
        return (float(e), float(n), float(u))

    def to_lla(self, enu: np.ndarray) -> np.ndarray:
        """ENU points (n x 3, m) as WGS84 (n x 3: degrees, degrees, m)."""
        assert self.origin is not None
        enu = np.atleast_2d(np.asarray(enu, dtype=float))
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], *self.origin)
        return np.stack([lat, lon, h], axis=-1)

    def report(self) -> dict[str, object]:
        """What `status.json` says of the frame."""
        return {
            "origin_lla": list(self.origin) if self.origin else None,
            "origin_from": self.source,
            "geo_records": self.converted,
            "warnings": list(self.warnings),
        }


@dataclass
class _Track:
    points: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, lon...
    stride: int = 1  # every `stride`-th estimate of the node is kept
    seen: int = 0


@dataclass
class GeoTracks:
    """Estimates given back in WGS84: each estimate's `lla`, and every node's track for a
    GeoJSON file. A node's track keeps every `stride`-th estimate, the stride doubling (and
    every other point kept) each time it would pass `MAX_TRACK_POINTS`."""

    frame: GeoFrame
    tracks: dict[str, _Track] = field(default_factory=dict)
    without_origin: int = 0

    def annotate(self, estimates: Sequence[Estimate]) -> list[Estimate]:
        """`estimates` with `lla` (degrees, degrees, m) among their extra fields; unchanged,
        and counted, while the frame has no origin."""
        rows = list(estimates)
        if not rows:
            return rows
        if self.frame.origin is None:
            self.without_origin += len(rows)
            return rows
        lla = self.frame.to_lla(np.array([e.xyz for e in rows]))
        out = []
        for est, (lat, lon, h) in zip(rows, lla, strict=True):
            point = (round(float(lat), 9), round(float(lon), 9), round(float(h), 4))
            out.append(replace(est, extra=est.extra | {"lla": list(point)}))
            self._keep(est.id, est.t, point)
        return out

    def _keep(self, node: str, t: float, lla: tuple[float, float, float]) -> None:
        track = self.tracks.setdefault(node, _Track())
        if track.seen % track.stride == 0:
            track.points.append((t, lla[1], lla[0], lla[2]))  # GeoJSON: longitude first
            if len(track.points) > MAX_TRACK_POINTS:
                track.points = track.points[::2]
                track.stride *= 2
        track.seen += 1

    def geojson(self) -> str:
        """A FeatureCollection: one LineString (a Point for one estimate) per node, its
        points in time order (an online run writes a node's estimates as they come)."""
        features = []
        for node, track in sorted(self.tracks.items()):
            points = sorted(track.points)
            coords = [[lon, lat, h] for _, lon, lat, h in points]
            geometry = (
                {"type": "Point", "coordinates": coords[0]}
                if len(coords) == 1
                else {"type": "LineString", "coordinates": coords}
            )
            props: dict[str, object] = {
                "id": node,
                "points": len(coords),
                "t_first": points[0][0],
                "t_last": points[-1][0],
                "every_nth_estimate": track.stride,
            }
            features.append({"type": "Feature", "properties": props, "geometry": geometry})
        doc = {
            "type": "FeatureCollection",
            "features": features,
            "properties": self.frame.report(),
        }
        return json.dumps(doc) + "\n"
