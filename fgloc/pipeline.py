"""The pipeline owns the loop: read the log, cut it into rounds, run the estimator, write the
estimates as they come, feed the visualiser, and collect timing and node status.

`run_online` and `run_batch` are what `fgloc track` and `fgloc smooth` call.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from fgloc.config import EstimatorConfig, write_config
from fgloc.errors import NoAnchorsError
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.frontend import NodeStatus
from fgloc.estimator.online import OnlineTracker, RoundResult
from fgloc.estimator.rounds import iter_rounds
from fgloc.io.sources import open_source
from fgloc.io.writers import EstimateWriter, write_status_json, write_tum_trajectory_files
from fgloc.logformat import ReadReport, iter_records
from fgloc.measurements import Anchor, Estimate, Fix, Record, Truth, vec3
from fgloc.viz.base import NullVisualiser, Visualiser


@dataclass
class RunSummary:
    estimates: list[Estimate]
    status: list[NodeStatus]
    counts: dict[str, int]
    report: ReadReport
    latencies_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    rounds: int = 0
    out_dir: Path | None = None


def read_records(spec: str, strict: bool = False) -> tuple[Iterator[Record], ReadReport]:
    """A lazy stream of the good records of a log (or a serial port) and its read report."""
    source = open_source(spec)
    report = ReadReport(source=source.name)
    return iter_records(source.lines(), report, strict=strict), report


def require_reference(records: Sequence[Record]) -> None:
    """A log must tie its ranges to the world: at least one anchor or absolute fix."""
    if not any(isinstance(r, Anchor | Fix) for r in records):
        raise NoAnchorsError(
            "the log has no anchor and no fix records: nothing ties its ranges to the world "
            "frame. Add the surveyed positions of the ground beacons as `anchor` records."
        )


class _ReferenceCheck:
    """Passes records through; fails once the first round shows no anchor or fix at all."""

    def __init__(self, records: Iterable[Record], rounds_to_wait: int = 30) -> None:
        self.records = records
        self.rounds_to_wait = rounds_to_wait

    def rounds(self, period_s: float) -> Iterator[list[Record]]:
        seen = False
        for n, rnd in enumerate(iter_rounds(self.records, period_s), start=1):
            seen = seen or any(isinstance(r, Anchor | Fix) for r in rnd)
            if not seen and n >= self.rounds_to_wait:
                require_reference(rnd)
            yield rnd
        if not seen:
            require_reference([])


def run_online(
    records: Iterable[Record],
    config: EstimatorConfig,
    report: ReadReport,
    out_dir: Path | None = None,
    viz: Visualiser | None = None,
    truth: Sequence[Truth] = (),
) -> RunSummary:
    """Causal tracking: one update per round, estimates written as they are produced."""
    viz = viz or NullVisualiser()
    tracker = OnlineTracker(config)
    writer = EstimateWriter(out_dir) if out_dir is not None else None
    summary = RunSummary([], [], {}, report, out_dir=out_dir)
    start = time.perf_counter()
    viz_ready = False
    for rnd in _ReferenceCheck(records).rounds(config.online.round_period_s):
        result = tracker.update(rnd)
        if not viz_ready:
            viz.setup(_anchors(tracker), truth)
            viz_ready = True
        summary.latencies_s.append(result.latency_s)
        summary.estimates += result.estimates
        summary.rounds += 1
        if writer is not None:
            writer.write(result.estimates)
        viz.update(result)
    summary.wall_s = time.perf_counter() - start
    if writer is not None:
        writer.close()
    summary.status, summary.counts = tracker.status(), dict(tracker.frontend.counts)
    _finish(summary, config)
    viz.finish()
    return summary


def run_batch(
    records: Iterable[Record],
    config: EstimatorConfig,
    report: ReadReport,
    out_dir: Path | None = None,
    viz: Visualiser | None = None,
    truth: Sequence[Truth] = (),
    progress: bool = True,
) -> RunSummary:
    """Offline smoothing of a whole log, then the smoothed estimates written and shown."""
    viz = viz or NullVisualiser()
    all_records = list(records)
    require_reference(all_records)
    smoother = BatchSmoother(config)
    start = time.perf_counter()
    with tqdm(total=len(all_records), unit="rec", disable=not progress, leave=False) as bar:
        result = smoother.smooth(all_records, progress=bar.update)
    summary = RunSummary(
        result.estimates,
        result.status,
        result.counts,
        report,
        wall_s=time.perf_counter() - start,
        rounds=result.rounds,
        out_dir=out_dir,
    )
    if out_dir is not None:
        with EstimateWriter(out_dir) as writer:
            writer.write(result.estimates)
    viz.setup({k: vec3(v[1]) for k, v in smoother.builder.anchors.items()}, truth)
    for rnd in _rounds_of(result.estimates, config.online.round_period_s):
        viz.update(rnd)
    _finish(summary, config)
    viz.finish()
    return summary


def _anchors(tracker: OnlineTracker) -> dict[str, tuple[float, float, float]]:
    return {
        k: (float(p[0]), float(p[1]), float(p[2])) for k, (_, p) in tracker.builder.anchors.items()
    }


def _rounds_of(estimates: Sequence[Estimate], period_s: float) -> Iterator[RoundResult]:
    """Smoothed estimates regrouped into rounds, to replay them in the viewer."""
    buckets: dict[int, list[Estimate]] = defaultdict(list)
    for est in estimates:
        buckets[int(est.t // period_s)].append(est)
    for k in sorted(buckets):
        yield RoundResult(t=(k + 1) * period_s, estimates=buckets[k])


def _finish(summary: RunSummary, config: EstimatorConfig) -> None:
    if summary.out_dir is None:
        return
    write_tum_trajectory_files(summary.estimates, summary.out_dir / "tum")
    write_status_json(summary.status, summary.counts, summary.out_dir / "status.json")
    write_config(config, summary.out_dir / "config.yaml")
