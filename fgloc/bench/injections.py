"""Faults injected into a log, for `fgloc bench badinput`: small pure functions from records
to records (the input is never changed; a record no fault touches is passed on as it is).

Each models one kind of bad input of issue 24: an anchor off its surveyed position
(`shift_anchor`), a GPS that jumps for a while (`jump_fixes`), a link NLOS for a long time
(`link_excess`), a node silent for a while that comes back elsewhere (`relocate`: its
records stop, and after the silence a stand-in's records carry its name). Times are on the
log's clock (s); a span is `[t0, t1)`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np

from fgloc.core.records import Anchor, Fix, Range, Record, record_time


def shift_anchor(
    records: Iterable[Record], anchor_id: str, offset_m: Sequence[float]
) -> list[Record]:
    """The anchor's surveyed position moved by `offset_m` (xyz): the log says it is where
    it is not."""
    d = np.asarray(offset_m, float)
    return [_moved(r, d) if isinstance(r, Anchor) and r.id == anchor_id else r for r in records]


def jump_fixes(
    records: Iterable[Record], node_id: str, t0: float, t1: float, offset_m: Sequence[float]
) -> list[Record]:
    """The node's fixes in `[t0, t1)` moved by `offset_m` (a GPS jump)."""
    d = np.asarray(offset_m, float)
    return [
        _moved(r, d) if isinstance(r, Fix) and r.id == node_id and t0 <= r.t < t1 else r
        for r in records
    ]


def link_excess(
    records: Iterable[Record], a: str, b: str, t0: float, t1: float, excess_m: float
) -> list[Record]:
    """The ranges between `a` and `b` (either way round) in `[t0, t1)` lengthened by
    `excess_m` (an NLOS path that persists)."""
    ends = {a, b}
    return [
        dataclasses.replace(r, range=round(r.range + excess_m, 4))
        if isinstance(r, Range) and {r.a, r.b} == ends and t0 <= r.t < t1
        else r
        for r in records
    ]


def relocate(
    records: Iterable[Record], node_id: str, stand_in: str, t0: float, t1: float
) -> list[Record]:
    """`node_id` goes silent at `t0` and comes back at `t1` where `stand_in` is: its records
    from `t0` are dropped, and `stand_in`'s from `t1` carry its name (the stand-in's own
    before then are dropped: it is not in the log). Works on truth records alike."""
    out: list[Record] = []
    for r in records:
        t, names = record_time(r), _names(r)
        if t is None or not ({node_id, stand_in} & names):
            out.append(r)
        elif stand_in in names:
            if t >= t1 and node_id not in names:
                out.append(_renamed(r, stand_in, node_id))
        elif t < t0:
            out.append(r)
    return out


def _names(r: Record) -> set[str]:
    if isinstance(r, Range):
        return {r.a, r.b}
    node = getattr(r, "id", None)
    return {node} if isinstance(node, str) else set()


def _renamed(r: Record, old: str, new: str) -> Record:
    if isinstance(r, Range):
        return dataclasses.replace(r, a=new if r.a == old else r.a, b=new if r.b == old else r.b)
    return dataclasses.replace(r, id=new)  # type: ignore[arg-type]


def _moved(r: Anchor | Fix, d: np.ndarray) -> Record:
    x, y, z = (round(float(v), 4) for v in np.asarray(r.xyz, float) + d)
    return dataclasses.replace(r, xyz=(x, y, z))
