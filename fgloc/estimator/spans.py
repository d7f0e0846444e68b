"""Spans of a log in time, each smoothed with some data either side of what it keeps: the
chunked smoother's (`chunked.py`), a rigid body's (`bodies.py`) and a node's among anchors
(`anchored.py`); and the states such a whole-graph smoother puts its ranges on."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.timebase import elapsed_reaches


@dataclass(frozen=True)
class ChunkSpan:
    """Data from `start_s` to `end_s` are smoothed; estimates from `keep_from_s` up to (not
    including) `keep_to_s` are kept."""

    start_s: float
    end_s: float
    keep_from_s: float
    keep_to_s: float


def chunk_spans(
    first_s: float,
    last_s: float,
    chunk_s: float,
    overlap_s: float,
    times: Sequence[float] | None = None,
) -> list[ChunkSpan]:
    """Spans of `chunk_s` tiling [first_s, last_s] from first_s, each widened by `overlap_s`
    on both sides; the last one keeps everything to the end. Given the record `times`
    (sorted), only the spans that keep one of them: a gap of 1e9 s in a log (a first record
    at t = 0) is not 1e7 empty chunks."""
    if not chunk_s > 0.0 or overlap_s < 0.0:
        raise ValueError(
            f"chunks need a positive length and an overlap >= 0: {chunk_s}, {overlap_s}"
        )
    n = max(1, int(np.ceil((last_s - first_s) / chunk_s)))
    ks = range(n) if times is None else _chunks_holding(times, first_s, chunk_s, n)
    spans = []
    for k in ks:
        keep_from = first_s + k * chunk_s
        keep_to = first_s + (k + 1) * chunk_s if k < n - 1 else np.inf
        spans.append(ChunkSpan(keep_from - overlap_s, keep_to + overlap_s, keep_from, keep_to))
    return spans


def _chunks_holding(times: Sequence[float], first_s: float, chunk_s: float, n: int) -> list[int]:
    """The indices of the chunks whose keep range [first + k c, first + (k + 1) c) holds a
    time (the last one: everything after its start), in order."""
    out: list[int] = []
    for t in times:
        k = min(max(int((t - first_s) // chunk_s), 0), n - 1)
        while k > 0 and t < first_s + k * chunk_s:
            k -= 1
        while k < n - 1 and t >= first_s + (k + 1) * chunk_s:
            k += 1
        if not out or out[-1] != k:
            out.append(k)
    return out


def state_spans(times: np.ndarray, span_s: float, overlap_s: float) -> list[ChunkSpan]:
    """The chunked smoother's spans over a whole-graph smoother's state times (sorted):
    only those that keep a state (`chunk_spans`: a gap in the log is no run of empty spans);
    one span if `span_s` is 0."""
    first, last = float(times[0]), float(times[-1])
    if span_s <= 0.0:
        return [ChunkSpan(-math.inf, math.inf, first, math.inf)]
    return chunk_spans(first, last, span_s, overlap_s, times.tolist())


def states_of(t: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Each sorted time's state index (a new state once `step_s` has passed since the
    current one's first range), and the states' times (their ranges' mean)."""
    pose = np.zeros(len(t), dtype=int)
    start, k = t[0], 0
    for i in range(1, len(t)):  # sequential by nature; one comparison a range
        if elapsed_reaches(start, float(t[i]), step_s):
            start, k = t[i], k + 1
        pose[i] = k
    sums = np.bincount(pose, t)
    return pose, sums / np.bincount(pose)


def span_window(
    t: np.ndarray, pose: np.ndarray, t0: float, t1: float
) -> tuple[np.ndarray, int, int]:
    """The ranges at times `t` from `t0` to `t1` (inclusive), as a mask, and the slice
    [first, last) of the states (`pose`: each range's) they fall on."""
    keep = (t >= t0) & (t <= t1)
    kept = pose[keep]
    first = int(kept[0]) if len(kept) else 0
    last = int(kept[-1]) + 1 if len(kept) else 0
    return keep, first, last
