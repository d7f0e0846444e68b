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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d

from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Estimate, Fix, GeoAnchor, GeoFix, GeoOrigin, Record, Vec3

MAX_TRACK_POINTS = 100_000  # per node in the GeoJSON; beyond, every other point is dropped


def parse_origin(text: str) -> Vec3:
    """`LAT,LON,H` (degrees, degrees, metres) as a WGS84 point; a `ConfigError` otherwise."""
    parts = [p.strip() for p in text.split(",")]
    try:
        lat, lon, h = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--origin {text!r}: LAT,LON,H in degrees, degrees and metres") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and np.isfinite(h)):
        raise ConfigError(f"--origin {text!r}: latitude -90..90, longitude -180..180")
    return (lat, lon, h)


@dataclass
class GeoFrame:
    """The log's local ENU frame on the WGS84 ellipsoid: its origin once known, where the
    origin came from, and how many records were placed in it."""

    origin: Vec3 | None = None
    source: str = ""
    converted: int = 0

    def __post_init__(self) -> None:
        if self.origin is not None and not self.source:
            self.source = "--origin"

    def localize(self, record: Record) -> Record:
        """A geo record as its ENU record (the frame's origin set by the first that needs
        it); any other record as it is."""
        if isinstance(record, GeoOrigin):
            if self.origin is None:
                self.origin, self.source = record.lla, "the log's geo_origin record"
            return record
        if not isinstance(record, GeoFix | GeoAnchor):
            return record
        if self.origin is None:
            self.origin, self.source = record.lla, f"the first geo record ({record.id})"
        xyz = self.to_enu(record.lla)
        self.converted += 1
        extra = record.extra | {"lla": list(record.lla)}
        if isinstance(record, GeoFix):
            return Fix(record.t, record.id, xyz, record.sigma, extra)
        return Anchor(record.id, xyz, record.sigma, extra)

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
        }


@dataclass
class GeoTracks:
    """Estimates given back in WGS84: each estimate's `lla`, and every node's track for a
    GeoJSON file (at most `MAX_TRACK_POINTS` a node: beyond, every other point is dropped)."""

    frame: GeoFrame
    tracks: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    thinned: dict[str, int] = field(default_factory=dict)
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
            out.append(_with_extra(est, {"lla": list(point)}))
            track = self.tracks.setdefault(est.id, [])
            track.append((point[1], point[0], point[2]))  # GeoJSON: longitude first
            if len(track) > MAX_TRACK_POINTS:
                self.tracks[est.id] = track[::2]
                self.thinned[est.id] = self.thinned.get(est.id, 1) * 2
        return out

    def geojson(self) -> str:
        """A FeatureCollection: one LineString (a Point for one estimate) per node."""
        features = []
        for node, coords in sorted(self.tracks.items()):
            geometry = (
                {"type": "Point", "coordinates": list(coords[0])}
                if len(coords) == 1
                else {"type": "LineString", "coordinates": [list(c) for c in coords]}
            )
            props: dict[str, object] = {"id": node, "points": len(coords)}
            if node in self.thinned:
                props["every_nth_estimate"] = self.thinned[node]
            features.append({"type": "Feature", "properties": props, "geometry": geometry})
        doc = {"type": "FeatureCollection", "features": features, "properties": self.frame.report()}
        return json.dumps(doc) + "\n"


def _with_extra(est: Estimate, more: dict[str, object]) -> Estimate:
    return Estimate(est.t, est.id, est.xyz, est.cov, est.vel, est.yaw, est.rpy, est.extra | more)


def geojson_path(out_dir: Path) -> Path:
    return out_dir / "tracks.geojson"
