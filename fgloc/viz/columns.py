"""Rows for Rerun, kept per entity and sent as columns (`send_columns`): one chunk per entity
per flush, instead of one per entity per round, so a recording is compact (`rerun rrd
stats` finds nothing to optimise) and a long one opens in seconds.

A live view flushes every round; a recording to a file flushes when an entity holds
`max_rows` rows, every `max_wait_s` of wall time, and at the end.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from fgloc.viz.style import TIMELINE


@dataclass
class _Rows:
    archetype: Any  # an archetype class with `.columns(**components)`
    times_s: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)  # instances per row
    components: dict[str, list[Any]] = field(default_factory=dict)  # flat over the rows
    shapes: dict[str, tuple[int, ...] | None] = field(default_factory=dict)  # of one item


class ColumnBuffer:
    """Per-entity rows of one archetype each, sent as columns on the `time` timeline."""

    def __init__(
        self, rec: rr.RecordingStream, max_rows: int = 20_000, max_wait_s: float = 60.0
    ) -> None:
        """Rows go out when an entity holds `max_rows`, and all of them every `max_wait_s`
        of wall time (a run killed loses at most that much of its view)."""
        self.rec = rec
        self.max_rows = max_rows
        self.max_wait_s = max_wait_s
        self._rows: dict[str, _Rows] = {}
        self._sent_at = time.monotonic()

    def add(self, path: str, archetype: Any, t: float, **components: Sequence[Any]) -> None:
        """One row of `path` at log time `t`: every component a sequence with one item per
        instance, all of the same length (zero: the entity shows nothing from `t` on)."""
        rows = self._rows.get(path)
        if rows is None and not any(len(v) for v in components.values()):
            return  # an empty row of an entity that never showed anything: nothing to clear
        if rows is None:
            rows = self._rows[path] = _Rows(archetype, components={k: [] for k in components})
        if rows.archetype is not archetype or rows.components.keys() != components.keys():
            raise ValueError(f"{path}: rows of one archetype with the same components")
        lengths = {len(v) for v in components.values()}
        if len(lengths) != 1:
            raise ValueError(f"{path}: components of different lengths {sorted(lengths)}")
        rows.times_s.append(t)
        rows.lengths.append(lengths.pop())
        for name, values in components.items():
            rows.components[name].extend(values)
            if len(values) and rows.shapes.get(name) is None:
                rows.shapes[name] = None if isinstance(values[0], str) else np.shape(values[0])
        if len(rows.times_s) >= self.max_rows:
            self._send(path, rows)
        if time.monotonic() - self._sent_at > self.max_wait_s:
            self.flush()

    def pending(self, path: str) -> tuple[list[float], list[int], dict[str, list[Any]]]:
        """The rows of `path` not sent yet: times, instances per row, flat components."""
        rows = self._rows.get(path)
        if rows is None:
            return [], [], {}
        return (
            list(rows.times_s),
            list(rows.lengths),
            {k: list(v) for k, v in rows.components.items()},
        )

    def scalar(self, path: str, t: float, value: float) -> None:
        self.add(path, rr.Scalars, t, scalars=[float(value)])

    def flush(self) -> None:
        """Send every entity's rows."""
        self._sent_at = time.monotonic()
        for path, rows in self._rows.items():
            if rows.times_s:
                self._send(path, rows)

    def _send(self, path: str, rows: _Rows) -> None:
        flat = {k: _array(v, rows.shapes.get(k, ())) for k, v in rows.components.items()}
        columns = rows.archetype.columns(**flat).partition(rows.lengths)
        self.rec.send_columns(
            path, indexes=[rr.TimeColumn(TIMELINE, duration=rows.times_s)], columns=columns
        )
        rows.times_s, rows.lengths = [], []
        rows.components = {k: [] for k in rows.components}


def _array(values: list[Any], shape: tuple[int, ...] | None) -> Any:
    """Numbers as one array of items of `shape` (strings stay a list; None: strings)."""
    if shape is None:
        return [str(v) for v in values]
    if not values:
        return np.zeros((0, *shape))
    return np.asarray(values)
