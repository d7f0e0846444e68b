"""Where one end of a measurement attaches to the graph: a keyframe at its time, between two
keyframes (GP interpolation, TrackIO's eq. 3 under constant velocity), after the newest
(it waits), too old, or another graph's node (a point with its prior)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import gtsam
import numpy as np

from factors import RangeEnd
from fgloc.estimator.chains import ExternalState, Keyframe


class Where(Enum):
    POINT = "point"  # a keyframe at the measurement's time
    BETWEEN = "between"  # between two live keyframes: interpolate
    LATER = "later"  # just after the newest keyframe: wait for the next
    TOO_OLD = "too old"  # before every live keyframe
    EXTERNAL = "external"  # a node of another graph: a point with its prior, at that time


@dataclass(frozen=True)
class Located:
    """Where one end of a measurement attaches to the graph."""

    where: Where
    key_p: int | None = None  # the keyframe (POINT) or the one before (BETWEEN)
    key_v: int | None = None
    before: Keyframe | None = None
    after: Keyframe | None = None
    t: float = 0.0
    external: ExternalState | None = None


PSD_FLOOR_M2 = 1e-6


def psd(cov: np.ndarray) -> np.ndarray:
    """`cov` made symmetric with eigenvalues of at least PSD_FLOOR_M2 (as it is if they are)."""
    sym = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(sym - PSD_FLOOR_M2 * np.eye(len(sym)))
        return sym
    except np.linalg.LinAlgError:
        w, u = np.linalg.eigh(sym)
        return (u * np.maximum(w, PSD_FLOOR_M2)) @ u.T


def interpolated(
    inner: gtsam.NonlinearFactor, end: Located, key_i: int, key_j: int
) -> gtsam.NonlinearFactor:
    """Wrap `inner` so that its state `key_i` is the GP interpolation at `end.t` between the
    keyframes around it."""
    before, after = end.before, end.after
    assert before is not None and after is not None and after.q_in is not None
    assert isinstance(inner, gtsam.NoiseModelFactor)
    return gtsam.WnoaInterpFactorPoint3(
        inner,
        {
            gtsam.StateData(before.key_p, before.key_v, before.t),
            gtsam.StateData(after.key_p, after.key_v, after.t),
        },
        {gtsam.StateData(key_i, key_j, end.t)},
        after.q_in,
        True,
    )


def range_end(end: Located, key: int | None = None) -> RangeEnd:
    """The end of a range as seen after the solve: a keyframe and a time offset from it
    (an external point: the key it was given)."""
    if end.where == Where.EXTERNAL:
        return RangeEnd(key)
    if end.where == Where.BETWEEN:
        assert end.before is not None
        return RangeEnd(end.before.key_p, end.before.key_v, end.t - end.before.t)
    return RangeEnd(end.key_p, end.key_v, 0.0)
