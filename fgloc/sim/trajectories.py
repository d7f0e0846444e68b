"""Trajectories as functions of time: world positions (m) at an array of times (s).

Walkers follow polylines at constant speed with sharp turns at the vertices, either around a
closed loop or back and forth; the UAV sweeps its path back and forth with smooth reversals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgloc.world.spaces import Point2


@dataclass(frozen=True)
class Static:
    """A node that does not move."""

    world_p: tuple[float, float, float]

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        return np.tile(np.asarray(self.world_p, dtype=float), (len(t_s), 1))


@dataclass(frozen=True)
class Polyline:
    """Constant-speed walk along a horizontal polyline at height `z_m`.

    `closed` walks the loop round and round; otherwise the walker turns back at each end.
    `bob_m` is the vertical bobbing of a helmet while walking (about 2 Hz).
    """

    vertices: tuple[Point2, ...]
    z_m: float
    speed_mps: float
    closed: bool
    phase_s: float = 0.0
    bob_m: float = 0.03

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        pts = np.asarray(self.vertices + ((self.vertices[0],) if self.closed else ()), float)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        length = cum[-1]
        s = (np.asarray(t_s) + self.phase_s) * self.speed_mps
        if self.closed:
            s = np.mod(s, length)
        else:
            s = np.mod(s, 2 * length)
            s = np.where(s > length, 2 * length - s, s)
        x = np.interp(s, cum, pts[:, 0])
        y = np.interp(s, cum, pts[:, 1])
        z = self.z_m + self.bob_m * np.sin(2 * np.pi * 2.0 * np.asarray(t_s))
        return np.column_stack([x, y, z])


def sinusoid_vertices(
    start: Point2, end: Point2, amplitude_m: float, periods: float, n: int = 120
) -> tuple[Point2, ...]:
    """Vertices of a sinusoid from `start` to `end`, displaced sideways by up to `amplitude_m`."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    axis = b - a
    normal = np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
    u = np.linspace(0.0, 1.0, n)
    pts = a + np.outer(u, axis) + np.outer(amplitude_m * np.sin(2 * np.pi * periods * u), normal)
    return tuple((float(x), float(y)) for x, y in pts)


def regular_polygon(
    center: Point2, perimeter_m: float, sides: int, rot: float = 0.0
) -> tuple[Point2, ...]:
    """A regular polygon of the given perimeter (a TRIANGLE is sides=3)."""
    radius = perimeter_m / sides / (2 * np.sin(np.pi / sides))
    ang = rot + 2 * np.pi * np.arange(sides) / sides
    return tuple(
        (float(center[0] + radius * np.cos(a)), float(center[1] + radius * np.sin(a))) for a in ang
    )


def rectangle(corner: Point2, width_m: float, height_m: float) -> tuple[Point2, ...]:
    x, y = corner
    return ((x, y), (x + width_m, y), (x + width_m, y + height_m), (x, y + height_m))


@dataclass(frozen=True)
class SweepPath:
    """The UAV's path: back and forth along a horizontal polyline, slowing smoothly to reverse.

    Arc length s(t) = L/2 (1 - cos(w t)) with w chosen so the mean speed is `speed_mps`;
    the altitude drifts slowly by `alt_wobble_m` around `z_m`.
    """

    vertices: tuple[Point2, ...]
    z_m: float
    speed_mps: float
    alt_wobble_m: float = 0.4

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        pts = np.asarray(self.vertices, float)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        length = cum[-1]
        omega = np.pi * self.speed_mps / length
        t = np.asarray(t_s, float)
        s = 0.5 * length * (1.0 - np.cos(omega * t))
        x = np.interp(s, cum, pts[:, 0])
        y = np.interp(s, cum, pts[:, 1])
        z = self.z_m + self.alt_wobble_m * np.sin(2 * np.pi * t / 47.0)
        return np.column_stack([x, y, z])


@dataclass(frozen=True)
class Raised:
    """A trajectory moved up by `dz_m` (the same path on a higher floor)."""

    base: Static | Polyline | SweepPath
    dz_m: float

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        return self.base.positions(t_s) + np.array([0.0, 0.0, self.dz_m])


Trajectory = Static | Polyline | SweepPath | Raised
