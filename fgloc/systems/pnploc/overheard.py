"""A tag's time difference of arrival from one overheard two-way-ranging exchange (PnPLoc
§II-B, eq. 1-3).

Anchor A (initiator) sends POLL, B answers RESPONSE after its delay D_B, A sends FINAL after
its delay D_A; A measures R_A (POLL to RESPONSE), B measures R_B (RESPONSE to FINAL), and the
tag T, which only listens, measures R_T1 (POLL to RESPONSE) and R_T2 (RESPONSE to FINAL),
each on its own clock. With the times of flight rho_AB, rho_AT, rho_BT:

    R_T1 = rho_AB + D_B + T_AB,   R_T2 = rho_AB + D_A - T_AB,   T_AB = rho_BT - rho_AT

and the tag's TDoA follows from the intervals alone:

    eq. 1:  T_AB = (D_A R_T1 - R_T2 R_A) / (R_A + D_A) + rho_AB
    eq. 2:  T_AB = (R_B R_T1 - R_T2 D_B) / (R_B + D_B) - rho_AB
    eq. 3:  T_AB = (D_A R_T1 - R_T2 R_A + R_B R_T1 - R_T2 D_B) / (2 (R_T1 + R_T2))

Each device's clock drift scales its own intervals, and cancels to first order: what is
left is a drift times a time of flight (picoseconds). Eq. 3 needs no rho_AB at all and is
the default; eq. 1-2 take it from the anchors' surveyed positions or, where those are
unknown, from the exchange itself (double-sided TWR). The log format's `tdoa` is in metres:
c T_AB = |p_b - p_tag| - |p_a - p_tag|.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fgloc.core.records import Tdoa, TwrOverheard

C_MPS = 299_792_458.0  # the speed of light in air is 0.03 % less: below this model's error
# an exchange whose three round trips (A's, B's, the tag's) disagree by more than this is
# not one exchange: two devices 20 ppm apart each way (802.15.4's bound), and a margin ...
MAX_DRIFT_RATIO = 50e-6
# ... plus a few nanoseconds of timestamp noise (a DW1000 stamps to 15.6 ps, its noise is
# about 0.1 ns; 3 ns is a metre of range)
MAX_TIMING_ERROR_S = 3e-9

Formulation = Literal["eq1", "eq2", "eq3"]


@dataclass(frozen=True)
class Rejected:
    """An exchange that gives no TDoA: what kind of fault (for counting) and the details."""

    kind: str
    reason: str


def tdoa_eq1(ra: float, da: float, rt1: float, rt2: float, rho_ab: float) -> float:
    """T_AB (s) from the initiator's intervals and the tag's (eq. 1)."""
    return (da * rt1 - rt2 * ra) / (ra + da) + rho_ab


def tdoa_eq2(rb: float, db: float, rt1: float, rt2: float, rho_ab: float) -> float:
    """T_AB (s) from the responder's intervals and the tag's (eq. 2)."""
    return (rb * rt1 - rt2 * db) / (rb + db) - rho_ab


def tdoa_eq3(ra: float, da: float, rb: float, db: float, rt1: float, rt2: float) -> float:
    """T_AB (s) from every interval, symmetric in A and B, with no rho_AB (eq. 3)."""
    return (da * rt1 - rt2 * ra + rb * rt1 - rt2 * db) / (2.0 * (rt1 + rt2))


def rho_from_exchange(ra: float, da: float, rb: float, db: float) -> float:
    """The anchors' time of flight (s) from the exchange itself: asymmetric double-sided
    TWR, (R_A R_B - D_A D_B) / (R_A + R_B + D_A + D_B), free of first-order drift."""
    return (ra * rb - da * db) / (ra + rb + da + db)


def rho_from_positions(world_p_a: np.ndarray, world_p_b: np.ndarray) -> float:
    """The anchors' time of flight (s) from their surveyed positions (m)."""
    return float(np.linalg.norm(np.subtract(world_p_b, world_p_a))) / C_MPS


def check_exchange(rec: TwrOverheard) -> Rejected | None:
    """Why the exchange cannot be one (a missing, non-positive or inconsistent interval),
    or None."""
    intervals = {"ra": rec.ra, "da": rec.da, "rb": rec.rb, "db": rec.db}
    intervals |= {"rt1": rec.rt1, "rt2": rec.rt2}
    for name, value in intervals.items():
        if not np.isfinite(value) or value <= 0.0:
            return Rejected("an interval missing or not positive", f"interval {name} is {value}")
    tag_round = rec.rt1 + rec.rt2
    tolerance = MAX_DRIFT_RATIO * tag_round + MAX_TIMING_ERROR_S
    for who, round_trip in (("A", rec.ra + rec.da), ("B", rec.rb + rec.db)):
        if abs(round_trip - tag_round) > tolerance:
            return Rejected(
                "round trips that disagree",
                f"{who}'s round trip {round_trip:.9g} s differs from the tag's "
                f"{tag_round:.9g} s by more than clock drift and timestamp noise",
            )
    return None


def tdoa_from_overheard(
    rec: TwrOverheard,
    world_anchors: Mapping[str, np.ndarray] | None = None,
    formulation: Formulation = "eq3",
) -> Tdoa | Rejected:
    """The tag's TDoA record (metres, the log format's sign) from one overheard exchange, by
    `formulation`; rho_AB (eq. 1-2) from `world_anchors` where both anchors are in it, else
    from the exchange. An impossible exchange, or a TDoA longer than the anchors' distance
    (no point is that much nearer one anchor), is rejected with its reason."""
    bad = check_exchange(rec)
    if bad is not None:
        return bad
    known = world_anchors is not None and rec.a in world_anchors and rec.b in world_anchors
    if known:
        assert world_anchors is not None
        rho_ab = rho_from_positions(world_anchors[rec.a], world_anchors[rec.b])
    else:
        rho_ab = rho_from_exchange(rec.ra, rec.da, rec.rb, rec.db)
    if formulation == "eq1":
        t_ab = tdoa_eq1(rec.ra, rec.da, rec.rt1, rec.rt2, rho_ab)
    elif formulation == "eq2":
        t_ab = tdoa_eq2(rec.rb, rec.db, rec.rt1, rec.rt2, rho_ab)
    else:
        t_ab = tdoa_eq3(rec.ra, rec.da, rec.rb, rec.db, rec.rt1, rec.rt2)
    if abs(t_ab) > rho_ab + MAX_TIMING_ERROR_S:
        return Rejected(
            "a TDoA longer than the anchors' distance",
            f"TDoA {C_MPS * t_ab:.3f} m exceeds the anchors' distance {C_MPS * rho_ab:.3f} m",
        )
    return Tdoa(rec.t, rec.tag, rec.a, rec.b, C_MPS * t_ab, None, rec.rx_dbm)


def tdoas_from_intervals(
    intervals_s: np.ndarray, rho_ab_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Many exchanges at once (rows of ra, da, rb, db, rt1, rt2 in seconds, and the anchors'
    times of flight): their eq. 3 TDoAs in metres, and which pass `check_exchange` and the
    anchors'-distance bound of `tdoa_from_overheard` (the same tests, vectorised)."""
    ra, da, rb, db, rt1, rt2 = np.asarray(intervals_s, dtype=float).T
    with np.errstate(invalid="ignore", divide="ignore"):
        positive = np.all(np.isfinite(intervals_s) & (intervals_s > 0.0), axis=1)
        tag_round = rt1 + rt2
        tolerance = MAX_DRIFT_RATIO * tag_round + MAX_TIMING_ERROR_S
        agree = (np.abs(ra + da - tag_round) <= tolerance) & (
            np.abs(rb + db - tag_round) <= tolerance
        )
        t_ab = tdoa_eq3(ra, da, rb, db, rt1, rt2)
        ok = positive & agree & (np.abs(t_ab) <= rho_ab_s + MAX_TIMING_ERROR_S)
    return C_MPS * np.where(ok, t_ab, 0.0), ok
