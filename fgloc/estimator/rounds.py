"""Grouping a record stream into ranging rounds: one estimator update per round."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from fgloc.measurements import Record, record_time


def iter_rounds(records: Iterable[Record], period_s: float) -> Iterator[list[Record]]:
    """Yield records in arrival order, cut into rounds of `period_s` of newest time.

    A round closes when a record at or past its end arrives; late records (older than the
    newest seen) and untimed ones (anchors) join the round they arrive in.
    """
    current: list[Record] = []
    bound: float | None = None
    for record in records:
        t = record_time(record)
        if t is not None:
            if bound is None:
                bound = t + period_s
            elif t >= bound:
                if current:
                    yield current
                    current = []
                steps = int((t - bound) // period_s) + 1
                bound += steps * period_s
        current.append(record)
    if current:
        yield current
