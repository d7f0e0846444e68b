"""Grouping a record stream into ranging rounds: one estimator update per round."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from fgloc.core.records import Record, record_time
from fgloc.core.timebase import grid_index

R = TypeVar("R")
RoundCutter = Callable[[Iterable[Record], float], Iterator[list[Record]]]


def iter_rounds(records: Iterable[Record], period_s: float) -> Iterator[list[Record]]:
    """Yield records in arrival order, cut into rounds of `period_s` of newest time.

    Rounds lie on a grid that starts at the first timed record, each round's edges computed
    from that origin (never accumulated, so a clock of 1.7e9 s cuts where a clock of 0 does).
    A round closes when a record at or past its end arrives; late records (older than the
    newest seen), untimed ones (anchors) and ones with a non-finite time join the round they
    arrive in. Rounds with no records are skipped in one step, however long the gap.
    """
    if not period_s > 0.0:
        raise ValueError(f"a round period must be positive, not {period_s}")
    current: list[Record] = []
    origin: float | None = None
    index = 0.0
    for record in records:
        t = record_time(record)
        if t is not None and math.isfinite(t):
            if origin is None:
                origin = t
            k = grid_index(t, origin, period_s)  # -inf far in the past: late, joins this round
            if k == math.inf:  # a forward jump floats cannot step over: a new grid from here
                origin, k, index = t, 0.0, -1.0
            if k > index:
                if current:
                    yield current
                    current = []
                index = k
        current.append(record)
    if current:
        yield current


def drive(
    step: Callable[[list[Record]], R],
    records: Iterable[Record],
    period_s: float,
    cut: RoundCutter = iter_rounds,
) -> Iterator[tuple[list[Record], R, float]]:
    """The round loop: the records cut into rounds of `period_s`, each handed to `step`;
    yields the round, what `step` returned and the wall time it took, s. Every command and
    benchmark that runs rounds runs them here."""
    for rnd in cut(records, period_s):
        t0 = time.perf_counter()
        out = step(rnd)
        yield rnd, out, time.perf_counter() - t0
