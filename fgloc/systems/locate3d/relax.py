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

import gtsam
import numpy as np

RANGE_FIRST_WEIGHT = 1e-3
UNIT_WEIGHT = 1.0 / np.deg2rad(4.0)  # as stiff as one bearing's angle
# (range rows' weight, unit rows' weight) per pass: the first is the convex relaxation
PASSES = ((RANGE_FIRST_WEIGHT, 0.0), (1.0, UNIT_WEIGHT), (1.0, UNIT_WEIGHT), (1.0, UNIT_WEIGHT))
RIDGE = 1e-6  # a faint unit-norm row: keeps the system well posed on the convex pass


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
    if len(frame) < 2:
        return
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
    pos = {n: int(gtsam.symbol("p", i)) for i, n in enumerate(members)}
    oriented = sorted(n for n in yaws if n in pos)
    cs = {n: int(gtsam.symbol("h", i)) for i, n in enumerate(oriented)}
    gauge = [] if len(fixed) >= 2 else oriented[:1]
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
    for n in oriented:
        rows.unit(cs[n], yaws[n], unit_weight)  # faint (RIDGE) on the first pass
    for n in gauge:
        rows.anchor(pos[n], frame[n])
        rows.heading(cs[n], yaws[n])
    x = rows.solve()
    if x is None:
        return
    for n in members:
        frame[n] = x.at(pos[n])
    for n in oriented:
        c, s = x.at(cs[n])
        if np.hypot(c, s) > 1e-6:
            yaws[n] = float(np.arctan2(s, c))


class _Rows:
    """The linear system as GTSAM Jacobian factors (whitened: unit noise), solved by GTSAM's
    sparse elimination, which orders a spatial graph far better than a general LU."""

    STIFF = 1e3  # weight of a gauge row

    def __init__(self) -> None:
        self.graph = gtsam.GaussianFactorGraph()
        self.unit3 = gtsam.noiseModel.Unit.Create(3)
        self.unit2 = gtsam.noiseModel.Unit.Create(2)
        self.unit1 = gtsam.noiseModel.Unit.Create(1)

    def bearing(self, pa: int, pb: int, ca: int, v: np.ndarray, w: float) -> None:
        vx, vy, vz = (float(x) for x in v)
        turn = np.array([[vx, -vy], [vy, vx], [0.0, 0.0]])
        eye = w * np.eye(3)
        self.graph.add(
            gtsam.JacobianFactor(
                pb, eye, pa, -eye, ca, -w * turn, np.array([0.0, 0.0, w * vz]), self.unit3
            )
        )

    def range(self, pa: int, pb: int, u: np.ndarray, r: float, w: float) -> None:
        row = w * np.asarray(u, dtype=float).reshape(1, 3)
        self.graph.add(gtsam.JacobianFactor(pb, row, pa, -row, np.array([w * r]), self.unit1))

    def anchor(self, p: int, xyz: np.ndarray) -> None:
        self.graph.add(
            gtsam.JacobianFactor(
                p, self.STIFF * np.eye(3), self.STIFF * np.asarray(xyz, dtype=float), self.unit3
            )
        )

    def unit(self, c: int, yaw_rad: float, w: float) -> None:
        """c² + s² = 1 linearized about the heading: c cos γ + s sin γ = 1."""
        w = max(w, RIDGE)
        row = w * np.array([[np.cos(yaw_rad), np.sin(yaw_rad)]])
        self.graph.add(gtsam.JacobianFactor(c, row, np.array([w]), self.unit1))

    def heading(self, c: int, yaw_rad: float) -> None:
        target = self.STIFF * np.array([np.cos(yaw_rad), np.sin(yaw_rad)])
        self.graph.add(gtsam.JacobianFactor(c, self.STIFF * np.eye(2), target, self.unit2))

    def solve(self) -> gtsam.VectorValues | None:
        try:
            return self.graph.optimize()
        except RuntimeError:  # a part the rows leave free: keep the replayed start there
            return None
