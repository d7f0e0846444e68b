"""Comparing log times so that the answer does not depend on the clock's origin.

A log's times are floats: at a clock of 1.7e9 s (Unix time) they resolve 0.24 us, and the
same log shifted by a constant has its differences rounded differently. Any test of an
elapsed time against a duration that sits on a data period (three 6 Hz rounds against
0.5 s) would then flip with the shift. Every such test goes through `elapsed_reaches`, which
treats differences within `TIME_EPS_S` as equal.
"""

from __future__ import annotations

TIME_EPS_S = 1e-6  # well above the rounding of a 1.7e9 s clock, far below any period


def elapsed_reaches(t_from: float, t_to: float, duration_s: float) -> bool:
    """`t_to - t_from >= duration_s`, up to clock rounding."""
    return t_to - t_from >= duration_s - TIME_EPS_S


def elapsed_exceeds(t_from: float, t_to: float, duration_s: float) -> bool:
    """`t_to - t_from > duration_s`, up to clock rounding."""
    return t_to - t_from > duration_s + TIME_EPS_S
