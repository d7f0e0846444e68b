"""Comparing log times so that the answer does not depend on the clock's origin.

A log's times are floats: at a clock of 1.7e9 s (Unix time) they resolve 0.24 us, and the
same log shifted by a constant has its differences rounded differently. Any test of an
elapsed time against a duration that sits on a data period (three 6 Hz rounds against
0.5 s) would then flip with the shift. Every such test goes through `elapsed_reaches`, which
treats differences within `TIME_EPS_S` as equal.
"""

from __future__ import annotations

import math

import numpy as np

TIME_EPS_S = 1e-6  # well above the rounding of a 1.7e9 s clock, far below any period


def elapsed_reaches(t_from: float, t_to: float, duration_s: float) -> bool:
    """`t_to - t_from >= duration_s`, up to clock rounding."""
    return t_to - t_from >= duration_s - TIME_EPS_S


def elapsed_exceeds(t_from: float, t_to: float, duration_s: float) -> bool:
    """`t_to - t_from > duration_s`, up to clock rounding."""
    return t_to - t_from > duration_s + TIME_EPS_S


def grid_index(t: float, origin: float, period_s: float) -> float:
    """The cell of a grid of `period_s` from `origin` that `t` falls in (a time on a cell's
    edge, up to clock rounding, starts that cell): a whole number as a float, so that the
    same times shifted by any constant fall in the same cells; +-inf when `t - origin` is too
    large for floats (a caller decides what that means)."""
    q = (t - origin + TIME_EPS_S) / period_s
    return float(math.floor(q)) if math.isfinite(q) else q


def nearest_index(sample_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each time in `t`, the index of the nearest time in `sample_t` (sorted, not
    empty); a tie goes to the earlier one."""
    right = np.clip(np.searchsorted(sample_t, t), 0, len(sample_t) - 1)
    left = np.clip(right - 1, 0, len(sample_t) - 1)
    return np.where(np.abs(sample_t[left] - t) <= np.abs(sample_t[right] - t), left, right)
