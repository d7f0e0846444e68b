"""The start's refinement: every bearing in a rigid group at once, as one sparse linear least
squares in the group's frame.

A levelled bearing v_ab (a's measured unit vector, turned by a's IMU tilt, times the range)
ties a's position, b's and a's heading: p_b - p_a = Rz(γ_a) v_ab. With c_a = cos γ_a and
s_a = sin γ_a as two unknowns of their own (c² + s² = 1 dropped), this is linear:

    p_b,x - p_a,x - (c_a v_x - s_a v_y) = 0
    p_b,y - p_a,y - (s_a v_x + c_a v_y) = 0
    p_b,z - p_a,z - v_z                 = 0

so the whole group solves in one sparse factorization, loops closed, no drift along the
replayed steps. Ranges enter linearized about the replayed start, (p_b - p_a)·u_ab = r_ab,
which settles the nodes placed by ranges alone. The group's gauge: its anchors' positions
where it has two or more, else its first oriented node's pose as replayed. The heading is
read back as atan2(s, c).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import spsolve

RANGE_FIRST_WEIGHT = 1e-3
UNIT_WEIGHT = 1.0 / np.deg2rad(4.0)  # as stiff as one bearing's angle
# (range rows' weight, unit rows' weight) per pass: the first is the convex relaxation
PASSES = ((RANGE_FIRST_WEIGHT, 0.0), (1.0, UNIT_WEIGHT), (1.0, UNIT_WEIGHT), (1.0, UNIT_WEIGHT))
RIDGE = 1e-9  # keeps the normal equations positive definite where a heading is unseen


def relax_group(
    frame: dict[str, np.ndarray],
    yaws: dict[str, float],
    level: Mapping[tuple[str, str], np.ndarray],
    ranges: Mapping[tuple[str, str], float],
    fixed: Mapping[str, np.ndarray],
    sigma_range_m: float = 0.1,
    sigma_angle_rad: float = float(np.deg2rad(4.0)),
) -> None:
    """Refine one group's positions (`frame`) and headings (`yaws`) in place. `fixed`: its
    anchors' positions (two or more), else empty. Twice: first with the ranges' rows faint
    (the replayed directions they are linearized about may be off by the drift this is
    here to remove; faint, they only settle what no bearing does), then at full weight
    about the first solution."""
    for range_weight, unit_weight in PASSES:
        _relax_once(
            frame,
            yaws,
            level,
            ranges,
            fixed,
            sigma_range_m,
            sigma_angle_rad,
            range_weight,
            unit_weight,
        )


def _relax_once(
    frame: dict[str, np.ndarray],
    yaws: dict[str, float],
    level: Mapping[tuple[str, str], np.ndarray],
    ranges: Mapping[tuple[str, str], float],
    fixed: Mapping[str, np.ndarray],
    sigma_range_m: float,
    sigma_angle_rad: float,
    range_weight: float,
    unit_weight: float,
) -> None:
    members = sorted(frame)
    if len(members) < 2:
        return
    pos = {n: 3 * i for i, n in enumerate(members)}
    oriented = sorted(n for n in yaws if n in pos)
    cs = {n: 3 * len(members) + 2 * i for i, n in enumerate(oriented)}
    gauge = {} if len(fixed) >= 2 else ({oriented[0]: True} if oriented else {})
    if not fixed and not gauge:
        return
    rows = _Rows()
    for (a, b), v in level.items():
        if a in cs and b in pos:
            w = 1.0 / max(sigma_range_m, float(np.linalg.norm(v)) * sigma_angle_rad)
            rows.bearing(pos[a], pos[b], cs[a], v, w)
    for (a, b), r in ranges.items():
        if a in pos and b in pos:
            d = frame[b] - frame[a]
            norm = float(np.linalg.norm(d))
            if norm > 1e-6:
                rows.range(pos[a], pos[b], d / norm, r, range_weight / sigma_range_m)
    for n, xyz in fixed.items():
        if n in pos:
            rows.anchor(pos[n], xyz)
    if unit_weight > 0:
        for n in oriented:
            rows.unit(cs[n], yaws[n], unit_weight)
    for n in gauge:
        rows.anchor(pos[n], frame[n])
        rows.heading(cs[n], yaws[n])
    x = rows.solve(3 * len(members) + 2 * len(oriented))
    if x is None:
        return
    for n in members:
        frame[n] = x[pos[n] : pos[n] + 3]
    for n in oriented:
        c, s = x[cs[n]], x[cs[n] + 1]
        if np.hypot(c, s) > 1e-6:
            yaws[n] = float(np.arctan2(s, c))


class _Rows:
    """A sparse system built row by row: A x = b, each row with its weight."""

    STIFF = 1e3  # weight of a gauge row

    def __init__(self) -> None:
        self.i: list[int] = []
        self.j: list[int] = []
        self.v: list[float] = []
        self.b: list[float] = []

    def _row(self, cols: list[int], vals: list[float], rhs: float, w: float) -> None:
        k = len(self.b)
        self.i += [k] * len(cols)
        self.j += cols
        self.v += [w * x for x in vals]
        self.b.append(w * rhs)

    def bearing(self, pa: int, pb: int, ca: int, v: np.ndarray, w: float) -> None:
        vx, vy, vz = (float(x) for x in v)
        self._row([pb, pa, ca, ca + 1], [1.0, -1.0, -vx, vy], 0.0, w)
        self._row([pb + 1, pa + 1, ca, ca + 1], [1.0, -1.0, -vy, -vx], 0.0, w)
        self._row([pb + 2, pa + 2], [1.0, -1.0], vz, w)

    def range(self, pa: int, pb: int, u: np.ndarray, r: float, w: float) -> None:
        cols = [pb, pb + 1, pb + 2, pa, pa + 1, pa + 2]
        self._row(cols, [*(float(x) for x in u), *(-float(x) for x in u)], r, w)

    def anchor(self, p: int, xyz: np.ndarray) -> None:
        for k in range(3):
            self._row([p + k], [1.0], float(xyz[k]), self.STIFF)

    def unit(self, c: int, yaw_rad: float, w: float) -> None:
        """c² + s² = 1 linearized about the heading: c cos γ + s sin γ = 1."""
        self._row([c, c + 1], [float(np.cos(yaw_rad)), float(np.sin(yaw_rad))], 1.0, w)

    def heading(self, c: int, yaw_rad: float) -> None:
        self._row([c], [1.0], float(np.cos(yaw_rad)), self.STIFF)
        self._row([c + 1], [1.0], float(np.sin(yaw_rad)), self.STIFF)

    def solve(self, n: int) -> np.ndarray | None:
        a = coo_matrix((self.v, (self.i, self.j)), shape=(len(self.b), n)).tocsr()
        normal = (a.T @ a).tocsc()
        normal = normal + RIDGE * coo_matrix((np.ones(n), (range(n), range(n))), shape=(n, n))
        x = spsolve(normal.tocsc(), a.T @ np.asarray(self.b))
        return np.asarray(x) if np.all(np.isfinite(x)) else None
