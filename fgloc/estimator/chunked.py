"""The offline smoother in bounded time per hour of log: the log cut into chunks of
`batch.chunk_s`, each smoothed on its own with `batch.overlap_s` of the neighbouring data on
either side, and each chunk's estimates kept over its own span only.

The whole-history smoother's cost per round grows with the history; a chunk's does not, so
the cost is linear in the log's length, and chunks are independent: `batch.workers` processes
smooth them side by side. The overlap gives every chunk's nodes the time to enter and settle
before the span it reports (an entry aperture is a few seconds) and a future after it.

Anchors and other untimed records go to every chunk. A chunk's counts are summed (the
overlaps' records counted in each chunk that reads them); each node's status is the one of the
last chunk it appears in.
"""

from __future__ import annotations

import bisect
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from functools import partial
from itertools import repeat

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Estimate, Record, record_time
from fgloc.core.results import NodeStatus
from fgloc.estimator.batch import BatchResult, BatchSmoother, ProgressFn
from fgloc.estimator.policy import PluginFactory
from fgloc.estimator.spans import ChunkSpan as ChunkSpan
from fgloc.estimator.spans import chunk_spans as chunk_spans

ChunkOutput = tuple[BatchResult, list[str]]
# (the chunk function, the chunks, their configurations) -> the outputs, in order
ChunkMap = Callable[..., Iterator[ChunkOutput]]


def smooth_chunk(
    records: list[Record], config: EstimatorConfig, plugins: Sequence[PluginFactory] = ()
) -> ChunkOutput:
    smoother = BatchSmoother(config, plugins=plugins)
    result = smoother.smooth(records)
    return result, smoother.warnings()


class ChunkedSmoother:
    """Smooths a log chunk by chunk; one main method, `smooth` (as `BatchSmoother`)."""

    def __init__(
        self,
        config: EstimatorConfig,
        chunk_map: ChunkMap | None = None,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        """`chunk_map` runs the chunks elsewhere (a Ray cluster: `fgloc.pipeline.distributed`), in
        order; by default they run in `batch.workers` local processes. `plugins`: as
        `BatchSmoother`'s, for every chunk."""
        self.config = config
        self.plugins = tuple(plugins)
        self.chunk_map = chunk_map
        self._status: dict[str, NodeStatus] = {}
        self._counts: Counter[str] = Counter()
        self._warnings: list[str] = []
        self._estimates: list[Estimate] = []
        self.anchors: dict[str, tuple[float, float, float]] = {}

    def smooth(self, records: Sequence[Record], progress: ProgressFn | None = None) -> BatchResult:
        start = time.perf_counter()
        untimed, timed = _split(records)
        self.anchors = {r.id: r.xyz for r in untimed if isinstance(r, Anchor)}
        times = [t for t, _ in timed]
        cfg = self.config.batch
        spans = (
            chunk_spans(times[0], times[-1], cfg.chunk_s, cfg.overlap_s, times)
            if times
            else [ChunkSpan(-np.inf, np.inf, -np.inf, np.inf)]
        )

        def between(lo: float, hi: float) -> slice:
            return slice(bisect.bisect_left(times, lo), bisect.bisect_left(times, hi))

        chunks = [untimed + [r for _, r in timed[between(s.start_s, s.end_s)]] for s in spans]
        workers = min(cfg.workers, len(chunks))
        rounds = 0
        local = workers > 1 and self.chunk_map is None
        with ProcessPoolExecutor(workers) if local else nullcontext() as pool:
            run = self.chunk_map or (pool.map if pool is not None else map)
            for span, out in zip(
                spans, run(self._chunk_fn(), chunks, repeat(self.config)), strict=True
            ):
                rounds += self._merge_one(out, span)
                if progress is not None:
                    kept = between(span.keep_from_s, span.keep_to_s)
                    progress(kept.stop - kept.start)
        self._estimates.sort(key=lambda e: (e.t, e.id))
        return BatchResult(
            self._estimates,
            self.status(),
            dict(self._counts),
            solve_s=time.perf_counter() - start,
            rounds=rounds,
        )

    def _chunk_fn(self) -> Callable[[list[Record], EstimatorConfig], ChunkOutput]:
        """`smooth_chunk` with this smoother's plug-ins (picklable, for a worker process)."""
        return partial(smooth_chunk, plugins=self.plugins)

    def _merge_one(self, out: tuple[BatchResult, list[str]], span: ChunkSpan) -> int:
        """Keep a chunk's estimates over its own span, its counts, statuses and warnings;
        returns its rounds."""
        result, warnings = out
        self._estimates += [e for e in result.estimates if span.keep_from_s <= e.t < span.keep_to_s]
        self._counts.update(result.counts)
        for st in result.status:
            self._status[st.node_id] = st
        self._warnings += [w for w in warnings if w not in self._warnings]
        return result.rounds

    def status(self) -> list[NodeStatus]:
        return list(self._status.values())

    def warnings(self) -> list[str]:
        return list(self._warnings)

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def anchor_positions(self) -> dict[str, tuple[float, float, float]]:
        return dict(self.anchors)

    def partial_estimates(self) -> list[Estimate]:
        """The chunks smoothed so far (with their covariances)."""
        return sorted(self._estimates, key=lambda e: (e.t, e.id))


def _split(records: Sequence[Record]) -> tuple[list[Record], list[tuple[float, Record]]]:
    """Untimed records (and any with a time that is not finite: they go everywhere), and the
    timed ones sorted by time."""
    untimed: list[Record] = []
    timed: list[tuple[float, Record]] = []
    for r in records:
        t = record_time(r)
        if t is None or not np.isfinite(t):
            untimed.append(r)
        else:
            timed.append((t, r))
    timed.sort(key=lambda item: item[0])
    return untimed, timed
