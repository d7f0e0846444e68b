"""The log reader's plausibility limits: one band per kind of value (docs/safety.md), shared
by the reader (`fgloc.io.logformat`) and the configuration (`fgloc.core.config`)."""

from __future__ import annotations

import math
from dataclasses import dataclass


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
