"""The true turns of a simulated walk, from its truth: where the walking direction changes
by `MIN_TURN_DEG` or more within `WINDOW_S` while the node moves faster than
`MIN_SPEED_MPS`, labelled when the direction has turned that far; turns closer than
`MERGE_S` are one. The labels turn detection is scored
against (`fgloc bench turns`)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from fgloc.core.records import Truth
from fgloc.eval.metrics import truth_tracks

MIN_TURN_DEG = 45.0
WINDOW_S = 1.5
MIN_SPEED_MPS = 0.3
MERGE_S = 2.0


def turn_times(truth: Iterable[Truth]) -> dict[str, list[float]]:
    """Each node's turn times (s), from its truth samples."""
    return {n: _turns(track.t, track.xyz[:, :2]) for n, track in truth_tracks(truth).items()}


def _turns(t: np.ndarray, xy: np.ndarray) -> list[float]:
    if len(t) < 3:
        return []
    step = np.diff(xy, axis=0)
    dt = np.maximum(np.diff(t), 1e-9)
    speed = np.linalg.norm(step, axis=1) / dt
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    mid = 0.5 * (t[1:] + t[:-1])
    out: list[float] = []
    for k in range(len(mid)):
        later = np.flatnonzero((mid > mid[k]) & (mid <= mid[k] + WINDOW_S))
        if speed[k] < MIN_SPEED_MPS or not len(later):
            continue
        moving = later[speed[later] >= MIN_SPEED_MPS]
        if not len(moving):
            continue
        turned = np.flatnonzero(np.rad2deg(np.abs(heading[moving] - heading[k])) >= MIN_TURN_DEG)
        if not len(turned):
            continue
        at = float(mid[moving[turned[0]]])  # when the direction has turned that far
        if not out or at - out[-1] > MERGE_S:
            out.append(at)
    return out
