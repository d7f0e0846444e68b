"""Range between a constant-velocity node state and another node, at the range's own time.

TrackIO eq. (1)-(3): a node with state (p, v) at keyframe time t_k is at p + v (t - t_k) when
the range is taken at t. The other end is either a known anchor, an estimated point (a state
at exactly the range time), or another constant-velocity state with its own time offset:

    e = |(p_a + v_a dt_a) - (p_b + v_b dt_b)| - range_measured          [m]

When both offsets are zero the model is GTSAM's native RangeFactor3, which the builder uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

NORM_EPS_M = 1e-9


@dataclass(frozen=True, slots=True)
class RangeEnd:
    """One end of a range: a position key, an optional velocity key and its time offset (s).

    `dt_s` is t_range - t_keyframe. With `world_p_known` set, the end is a known point and
    has no keys at all.
    """

    key_p: int | None = None
    key_v: int | None = None
    dt_s: float = 0.0
    world_p_known: tuple[float, float, float] | None = None

    @property
    def keys(self) -> list[int]:
        return [k for k in (self.key_p, self.key_v) if k is not None]

    @property
    def is_point(self) -> bool:
        """An estimated position with no time offset: what RangeFactor3 can take."""
        return self.key_p is not None and (self.key_v is None or self.dt_s == 0.0)


def end_position(end: RangeEnd, world_points: Mapping[int, np.ndarray]) -> np.ndarray | None:
    """An end where it was at the range's time: its keyframe's position moved on by its
    velocity over `dt_s` (a known point as it is); None if a key is not in `world_points`."""
    if end.world_p_known is not None:
        return np.asarray(end.world_p_known, dtype=float)
    if any(k not in world_points for k in end.keys):
        return None
    assert end.key_p is not None
    p = np.asarray(world_points[end.key_p], dtype=float)
    return p + end.dt_s * world_points[end.key_v] if end.key_v is not None else p


def cv_range_residual(
    world_p_a: np.ndarray,
    world_v_a: np.ndarray,
    dt_a_s: float,
    world_p_b: np.ndarray,
    world_v_b: np.ndarray,
    dt_b_s: float,
    range_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual (1,) and its Jacobians (1x3 each) w.r.t. p_a, v_a, p_b, v_b."""
    diff = (world_p_a + dt_a_s * world_v_a) - (world_p_b + dt_b_s * world_v_b)
    dist = float(np.sqrt(diff @ diff + NORM_EPS_M**2))
    unit = (diff / dist).reshape(1, 3)
    residual = np.array([dist - range_m])
    return residual, unit, dt_a_s * unit, -unit, -dt_b_s * unit


def _end_state(values: gtsam.Values, end: RangeEnd) -> tuple[np.ndarray, np.ndarray]:
    if end.world_p_known is not None:
        return np.asarray(end.world_p_known, dtype=float), np.zeros(3)
    assert end.key_p is not None
    vel = values.atPoint3(end.key_v) if end.key_v is not None else np.zeros(3)
    return values.atPoint3(end.key_p), vel


def _error(
    end_a: RangeEnd,
    end_b: RangeEnd,
    range_m: float,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[np.ndarray] | None,
) -> np.ndarray:
    p_a, v_a = _end_state(values, end_a)
    p_b, v_b = _end_state(values, end_b)
    residual, H_pa, H_va, H_pb, H_vb = cv_range_residual(
        p_a, v_a, end_a.dt_s, p_b, v_b, end_b.dt_s, range_m
    )
    if jacobians is not None:
        blocks = []
        if end_a.key_p is not None:
            blocks.append(H_pa)
        if end_a.key_v is not None:
            blocks.append(H_va)
        if end_b.key_p is not None:
            blocks.append(H_pb)
        if end_b.key_v is not None:
            blocks.append(H_vb)
        for i, block in enumerate(blocks):
            jacobians[i] = block
    return residual


def cv_range_factor(
    end_a: RangeEnd,
    end_b: RangeEnd,
    range_m: float,
    noise: gtsam.noiseModel.Base,
    prefer_native: bool = True,
) -> gtsam.NonlinearFactor:
    """The GTSAM factor of one range: native RangeFactor3 when both ends are plain points
    (unless `prefer_native` is off), otherwise a CustomFactor over the ends' keys."""
    if end_a.world_p_known is not None and end_b.world_p_known is not None:
        raise ValueError("a range between two known points constrains nothing")
    if prefer_native and end_a.is_point and end_b.is_point:
        assert end_a.key_p is not None and end_b.key_p is not None
        return gtsam.RangeFactor3(end_a.key_p, end_b.key_p, range_m, noise)
    keys = end_a.keys + end_b.keys
    return gtsam.CustomFactor(noise, keys, partial(_error, end_a, end_b, range_m))
