"""The pipeline owns the loop: read the log, cut it into rounds, run the estimator, write the
estimates as they come, feed the visualiser, and collect timing and node status.

`run_online` and `run_batch` are what `fgloc track` and `fgloc smooth` call.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgloc.core import stops
from fgloc.core.config import EstimatorConfig, config_yaml
from fgloc.core.errors import Interrupted, NoAnchorsError, WorkerError
from fgloc.core.memory import Reservoir, release_free_heap
from fgloc.core.progress import progress_bar as tqdm  # a bar on a terminal only
from fgloc.core.records import Anchor, Estimate, Fix, Record, Truth, Vec3
from fgloc.core.results import NodeStatus, RangeResidual, RoundResult
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.chunked import ChunkedSmoother, ChunkMap
from fgloc.estimator.decoupled import DecoupledTracker
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.policy import PluginFactory
from fgloc.estimator.rounds import drive, iter_rounds
from fgloc.io.geo import GeoFrame, GeoTracks
from fgloc.io.logformat import (
    DEFAULT_LIMITS,
    PlausibilityLimits,
    ReadReport,
    finite_estimates,
    iter_records,
)
from fgloc.io.outputs import RunOutputs
from fgloc.io.sources import open_source
from fgloc.io.writers import status_document
from fgloc.systems.pnploc.fleet import TagFleet
from fgloc.systems.pnploc.plugin import PnplocPlugin
from fgloc.systems.trackio.hops import HopEstimator, RoundHops, hops_offline
from fgloc.systems.trackio.plugin import TrackioPlugin
from fgloc.viz.base import NullVisualiser, Visualiser


@dataclass
class RunSummary:
    """How a run went. `estimates` holds every estimate only when the caller asked to keep
    them (`keep_estimates`); a long online run writes them out and keeps none in memory."""

    report: ReadReport
    out_dir: Path | None = None
    estimates: list[Estimate] = field(default_factory=list)
    n_estimates: int = 0
    status: list[NodeStatus] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    latencies_s: Reservoir = field(default_factory=Reservoir)  # a bounded sample
    wall_s: float = 0.0
    rounds: int = 0
    state: str = "running"
    t_last: float | None = None
    extra_status: Callable[[], dict[str, Any]] | None = None  # e.g. the live links' counts
    not_finite: int = 0  # estimates a diverged solve gave with a non-finite time or position

    def finite(self, estimates: Sequence[Estimate]) -> list[Estimate]:
        """The estimates that can be written (finite time and position); the rest counted."""
        kept, dropped = finite_estimates(estimates)
        self.not_finite += dropped
        return kept

    def add(self, estimates: Sequence[Estimate], keep: bool) -> None:
        self.n_estimates += len(estimates)
        if keep:
            self.estimates += estimates
        if estimates:
            self.t_last = max(self.t_last or -math.inf, max(e.t for e in estimates))

    def document(self) -> dict[str, Any]:
        """The `status.json` of the run as it stands."""
        run = {
            "state": self.state,
            "rounds": self.rounds,
            "estimates": self.n_estimates,
            "t_last": self.t_last,
            "wall_s": round(self.wall_s, 3),
        }
        doc = status_document(self.status, self.counts, self.report, run, self.warnings)
        if self.extra_status is not None:
            doc["live"] = self.extra_status()
        return doc


def read_records(
    spec: str,
    strict: bool = False,
    limits: PlausibilityLimits = DEFAULT_LIMITS,
    origin: Vec3 | None = None,
    geo: GeoFrame | None = None,
) -> tuple[Iterator[Record], ReadReport]:
    """A lazy stream of the good records of a log (or a serial port) and its read report;
    a value outside `limits` (the configuration's `limits` section) is a bad line. Geo
    records are placed in ENU about `origin` (WGS84), or the log's own, in `geo` (a frame
    several logs share) or a frame of this log's (`fgloc.io.geo`)."""
    source = open_source(spec)
    report = ReadReport(source=source.name, geo=geo if geo is not None else GeoFrame(origin))
    return iter_records(source.lines(), report, strict=strict, limits=limits), report


def require_reference(records: Sequence[Record]) -> None:
    """A log must tie its ranges to the world: at least one anchor or absolute fix."""
    if not any(isinstance(r, Anchor | Fix) for r in records):
        raise NoAnchorsError(
            "the log has no anchor and no fix records: nothing ties its ranges to the world "
            "frame. Add the surveyed positions of the ground beacons as `anchor` records."
        )


RoundCutter = Callable[[Iterable[Record], float], Iterator[list[Record]]]


class _ReferenceCheck:
    """A round cutter that passes the rounds through and fails once the first rounds show no
    anchor or fix at all."""

    def __init__(self, rounds_to_wait: int = 30, cut: RoundCutter = iter_rounds) -> None:
        self.rounds_to_wait = rounds_to_wait
        self.cut = cut

    def rounds(self, records: Iterable[Record], period_s: float) -> Iterator[list[Record]]:
        seen = False
        for n, rnd in enumerate(self.cut(records, period_s), start=1):
            seen = seen or any(isinstance(r, Anchor | Fix) for r in rnd)
            if not seen and n >= self.rounds_to_wait:
                require_reference(rnd)
            yield rnd
        if not seen:
            require_reference([])


def _ended(summary: RunSummary, err: BaseException | None) -> None:
    """Record how the run ended: finished, interrupted (Ctrl-C, SIGTERM) or failed."""
    if err is None:
        summary.state = "finished"
    elif isinstance(err, KeyboardInterrupt | Interrupted):
        summary.state = "interrupted"
    else:
        summary.state = f"failed: {err}"


def run_online(
    records: Iterable[Record],
    config: EstimatorConfig,
    report: ReadReport,
    out_dir: Path | None = None,
    viz: Visualiser | None = None,
    truth: Sequence[Truth] = (),
    keep_estimates: bool = False,
    cut: RoundCutter = iter_rounds,
    on_round: Callable[[RoundResult, RunSummary], None] | None = None,
    extra_status: Callable[[], dict[str, Any]] | None = None,
    geo: GeoTracks | None = None,
) -> RunSummary:
    """Causal tracking: one update per round, estimates written as they are produced and
    `status.json` refreshed every few seconds, so an interrupted run keeps what it did.

    `cut` groups the records into rounds (a live source cuts on idle links too, see
    `fgloc.pipeline.merge`); `on_round` is called after each round has been written and shown;
    `extra_status` adds a `live` section to `status.json`; `geo` gives every estimate in
    WGS84 too (`lla`) and writes DIR/tracks.geojson."""
    viz = viz or NullVisualiser()
    tracker = make_tracker(config)
    outputs = (
        RunOutputs(out_dir, config_yaml(config), inputs=[report.source], geo=geo)
        if out_dir is not None
        else None
    )
    summary = RunSummary(report, out_dir=out_dir)
    summary.extra_status = extra_status
    hops = RoundHops(HopEstimator(config.online.hop_window_s))
    start = time.perf_counter()
    error: BaseException | None = None
    try:
        checked = _ReferenceCheck(cut=cut)
        for rnd, result, _ in drive(
            tracker.update, records, config.online.round_period_s, cut=checked.rounds
        ):
            hops.update(rnd, result.t)
            result.estimates = hops.annotate(summary.finite(result.estimates))
            if summary.rounds == 0:
                viz.setup(_anchors(tracker), truth)
            summary.rounds += 1
            summary.latencies_s.add(result.latency_s)
            summary.add(result.estimates, keep_estimates)
            if outputs is not None:
                with stops.held():  # the round's lines go out whole, in every file
                    outputs.write(result.estimates)
            viz.update(result)
            if on_round is not None:  # the round's estimates are out: written and shown
                on_round(result, summary)
            if outputs is not None and outputs.due():
                _snapshot(summary, tracker, start, hops)
                with stops.held():  # no temporary file left half-written
                    outputs.checkpoint(summary.document())
                release_free_heap()
    except BaseException as err:
        error = err
        raise
    finally:
        with stops.held():  # a signal now must not cut the final flush short
            _close_online(summary, error, tracker, start, hops, outputs)
            if error is not None:
                viz.close()
    try:
        viz.finish()
    finally:
        viz.close()
    return summary


def _close_online(
    summary: RunSummary,
    error: BaseException | None,
    tracker: OnlineTracker | DecoupledTracker | TagFleet,
    start: float,
    hops: RoundHops,
    outputs: RunOutputs | None,
) -> None:
    """The end of an online run: how it ended, the final node status and `status.json`."""
    _ended(summary, error)
    try:
        _snapshot(summary, tracker, start, hops)
    except WorkerError as err:  # the graphs' workers failed: the last snapshot stands
        summary.warnings = [*summary.warnings, f"final node status not read: {err}"]
    finally:
        if isinstance(tracker, DecoupledTracker | TagFleet):
            tracker.close()
    if outputs is not None:
        outputs.close(summary.document())


Tracker = OnlineTracker | DecoupledTracker | TagFleet
__all__ = ["SYSTEMS", "make_smoother", "make_tracker"]

# the systems that plug into the estimator (`fgloc.estimator.policy.Plugin`), in the order
# their hooks are called; a log's records reach each system's through the frontend
SYSTEMS: tuple[PluginFactory, ...] = (TrackioPlugin, PnplocPlugin)


def make_tracker(config: EstimatorConfig) -> Tracker:
    """The one engine factory: the online tracker `config.online.engine` names (the joint
    graph, the decoupled shards, or one filter per PnPLoc tag), with every system plugged
    in."""
    if config.online.engine == "decoupled":
        return DecoupledTracker(config, plugins=SYSTEMS)
    if config.online.engine == "tagfilter":
        return TagFleet(config, config.online.workers)
    return OnlineTracker(config, plugins=SYSTEMS)


def make_smoother(
    config: EstimatorConfig, chunked: bool = False, chunk_map: ChunkMap | None = None
) -> BatchSmoother | ChunkedSmoother:
    """The one batch factory: the whole-log smoother, or the log in chunks (run by
    `chunk_map`, a Ray cluster, where it is given; else in `batch.workers` processes)."""
    if chunked:
        return ChunkedSmoother(config, chunk_map, plugins=SYSTEMS)
    return BatchSmoother(config, plugins=SYSTEMS)


def _snapshot(
    summary: RunSummary,
    tracker: OnlineTracker | DecoupledTracker | TagFleet | BatchSmoother | ChunkedSmoother,
    start: float,
    hops: RoundHops | None = None,
) -> None:
    summary.wall_s = time.perf_counter() - start
    summary.status = tracker.status()
    if hops is not None:
        hops.status(summary.status)
    summary.counts = tracker.counts()
    if summary.not_finite:
        summary.counts["estimates not written: a non-finite time or position"] = summary.not_finite
    summary.warnings = tracker.warnings()


def run_batch(
    records: Iterable[Record],
    config: EstimatorConfig,
    report: ReadReport,
    out_dir: Path | None = None,
    viz: Visualiser | None = None,
    truth: Sequence[Truth] = (),
    progress: bool = True,
    chunk_map: ChunkMap | None = None,
    geo: GeoTracks | None = None,
) -> RunSummary:
    """Offline smoothing of a whole log, then the smoothed estimates written and shown.
    Interrupted, it writes the estimates of the data smoothed so far (without covariances)
    and says so in `status.json`."""
    viz = viz or NullVisualiser()
    all_records = list(records)
    require_reference(all_records)
    outputs = (
        RunOutputs(out_dir, config_yaml(config), inputs=[report.source], geo=geo)
        if out_dir is not None
        else None
    )
    chunked = config.batch.chunk_s > 0
    smoother = make_smoother(config, chunked, chunk_map)
    summary = RunSummary(report, out_dir=out_dir)
    start = time.perf_counter()

    def advance(n_records: int) -> None:
        bar.update(n_records)
        if outputs is not None and outputs.due():
            _snapshot(summary, smoother, start)
            with stops.held():  # no temporary file left half-written
                outputs.checkpoint(summary.document())

    hops: RoundHops | None = None
    error: BaseException | None = None
    try:
        with tqdm(total=len(all_records), unit="rec", disable=not progress, leave=False) as bar:
            result = smoother.smooth(all_records, progress=advance)
        residuals = result.residuals
        summary.rounds = result.rounds
        hops, annotated = hops_offline(
            all_records, result.estimates, config.online.hop_window_s, config.online.round_period_s
        )
        summary.add(summary.finite(annotated), keep=True)
    except BaseException as err:
        error = err
        raise
    finally:
        with stops.held():  # later signals are noted: the estimates so far are written whole
            if isinstance(error, KeyboardInterrupt | Interrupted):
                summary.add(summary.finite(smoother.partial_estimates()), keep=True)
            _ended(summary, error)
            _snapshot(summary, smoother, start, hops)
            if outputs is not None:
                outputs.write(summary.estimates)
                outputs.close(summary.document())
            if error is not None:
                viz.close()
    try:
        viz.setup(smoother.anchor_positions(), truth)
        for rnd in _rounds_of(summary.estimates, config.online.round_period_s, residuals):
            viz.update(rnd)
        viz.finish()
    finally:
        viz.close()
    return summary


def _anchors(
    tracker: OnlineTracker | DecoupledTracker | TagFleet,
) -> dict[str, tuple[float, float, float]]:
    return {
        k: (float(p[0]), float(p[1]), float(p[2])) for k, p in tracker.anchor_positions().items()
    }


def _rounds_of(
    estimates: Sequence[Estimate], period_s: float, residuals: Sequence[RangeResidual] = ()
) -> Iterator[RoundResult]:
    """Smoothed estimates and the ranges' residuals at the smoothed solution regrouped
    into rounds, to replay them in the viewer."""
    buckets: dict[int, list[Estimate]] = defaultdict(list)
    ranges: dict[int, list[RangeResidual]] = defaultdict(list)
    for est in estimates:
        buckets[int(est.t // period_s)].append(est)
    for res in residuals:
        ranges[int(res.t // period_s)].append(res)
    for k in sorted(buckets.keys() | ranges.keys()):
        yield RoundResult(t=(k + 1) * period_s, estimates=buckets[k], residuals=ranges[k])
