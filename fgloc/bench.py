"""`fgloc bench trackio`: the simulated TrackIO testbed, seeds side by side, for naive
multilateration, TrackIO's location-velocity solver, fgloc online and fgloc batch; then how
the online update time grows with the number of nodes, and the batch time of a long log."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.baselines.trackio import BaselineTracker
from fgloc.config import EstimatorConfig
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval import evaluate
from fgloc.measurements import Estimate, Record, Truth
from fgloc.sim.trackio import TrackioScenario, simulate_trackio

METHODS = ("naive", "trackio", "fgloc-online", "fgloc-online-nocov", "fgloc-batch")
CLASSES = {
    "static": ("hop1-static",),
    "walking": ("hop1-walking",),
    "hop2": ("hop2-static", "hop2-walking"),
    "uav": ("uav",),
}


@dataclass
class MethodRun:
    estimates: list[Estimate]
    round_latency_s: list[float]
    wall_s: float
    rounds: int


@dataclass
class MethodStats:
    errors: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    coverage: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    latency_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    rounds: int = 0


def run_method(method: str, records: Sequence[Record], config: EstimatorConfig) -> MethodRun:
    """Run one method over one log, timing every round (batch: the whole solve)."""
    period = config.online.round_period_s
    if method == "fgloc-batch":
        start = time.perf_counter()
        res = BatchSmoother(config).smooth(records)
        wall = time.perf_counter() - start
        return MethodRun(res.estimates, [wall / max(res.rounds, 1)], wall, res.rounds)
    step: Callable[[list[Record]], list[Estimate]]
    if method.startswith("fgloc-online"):
        if method.endswith("nocov"):  # the same tracker, estimates without covariances
            config = config.model_copy(
                update={"online": config.online.model_copy(update={"covariance": False})}
            )
        tracker = OnlineTracker(config)
        step = lambda rnd: tracker.update(rnd).estimates  # noqa: E731
    else:
        baseline = BaselineTracker(method, period_s=period)
        step = baseline.update
    estimates, latency = [], []
    start = time.perf_counter()
    for rnd in iter_rounds(records, period):
        t0 = time.perf_counter()
        estimates += step(rnd)
        latency.append(time.perf_counter() - t0)
    return MethodRun(estimates, latency, time.perf_counter() - start, len(latency))


def accuracy_bench(
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    methods: Sequence[str] = METHODS,
    log: Callable[[str], None] = print,
) -> dict[str, MethodStats]:
    stats = {m: MethodStats() for m in methods}
    for seed in seeds:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s))
        span = (sim.scenario.t0_s, sim.scenario.t0_s + duration_s)
        for method in methods:
            run = run_method(method, sim.records, config)
            _accumulate(stats[method], run, sim.truth, span)
            log(f"  seed {seed} {method:<13} {run.wall_s:7.2f} s")
    return stats


def _accumulate(
    stats: MethodStats, run: MethodRun, truth: Sequence[Truth], span: tuple[float, float]
) -> None:
    result = evaluate(run.estimates, truth, span)
    by_group = result.by_group()
    for name, groups in CLASSES.items():
        for g in groups:
            if g in result.errors_h:
                stats.errors[name].append(result.errors_h[g])
                stats.coverage[name].append(by_group[g].coverage)
    stats.latency_s += run.round_latency_s
    stats.wall_s += run.wall_s
    stats.rounds += run.rounds


def format_accuracy(stats: dict[str, MethodStats]) -> str:
    head = (
        f"{'method':<20}"
        + "".join(f"{c + ' med':>12}{'p90':>7}" for c in CLASSES)
        + f"{'cover':>8}{'lat p50':>9}{'lat p99':>9}{'rounds/s':>10}"
    )
    rows = [
        "horizontal error (m) per class, seeds pooled; latency per 6 Hz round (ms)",
        head,
        "-" * len(head),
    ]
    for method, s in stats.items():
        cells = []
        for c in CLASSES:
            e = np.concatenate(s.errors[c]) if s.errors[c] else np.zeros(0)
            med, p90 = np.percentile(e, [50, 90]) if len(e) else (np.nan, np.nan)
            cells.append(f"{med:>12.2f}{p90:>7.2f}")
        cover = np.mean([v for c in ("static", "walking", "hop2") for v in s.coverage[c]])
        lat = np.asarray(s.latency_s) * 1e3
        p50, p99 = np.percentile(lat, [50, 99]) if len(lat) else (np.nan, np.nan)
        rate = s.rounds / s.wall_s if s.wall_s else np.nan
        rows.append(
            f"{method:<20}" + "".join(cells) + f"{100 * cover:>7.1f}%{p50:>9.1f}{p99:>9.1f}"
            f"{rate:>10.0f}"
        )
    return "\n".join(rows)


@dataclass
class ScaleRow:
    nodes: int
    rounds: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    realtime: bool


def scale_bench(
    node_counts: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    seed: int = 1,
    log: Callable[[ScaleRow], None] | None = None,
) -> list[ScaleRow]:
    """Online update time against the number of responders (hop1 : hop2 as in the testbed).

    Larger counts are skipped once one is slower than twice real time at the median."""
    rows = []
    period = config.online.round_period_s
    for n in node_counts:
        sc = _scaled_scenario(n, duration_s, seed)
        run = run_method("fgloc-online", simulate_trackio(sc).records, config)
        lat = np.asarray(run.round_latency_s[int(3.0 / period) :]) * 1e3  # after start-up
        p50, p99 = np.percentile(lat, [50, 99])
        row = ScaleRow(n, len(lat), p50, p99, lat.max(), bool(p99 < 1e3 * period))
        rows.append(row)
        if log is not None:
            log(row)
        if p50 > 2 * 1e3 * period:
            break
    return rows


def _scaled_scenario(n: int, duration_s: float, seed: int) -> TrackioScenario:
    """n responders in the testbed's proportions: 3 static : 3 walking hop1, 2 : 1 hop2."""
    parts = np.array([3, 3, 2, 1], float) * n / 9.0
    counts = np.floor(parts).astype(int)
    counts[np.argsort(counts - parts)[: n - counts.sum()]] += 1
    return TrackioScenario(
        seed=seed,
        duration_s=duration_s,
        n_hop1_static=int(counts[0]),
        n_hop1_walking=int(counts[1]),
        n_hop2_static=int(counts[2]),
        n_hop2_walking=int(counts[3]),
    )


def format_scale_header(period_s: float) -> str:
    return (
        "online update time per round against node count "
        f"(real time: p99 < {1e3 * period_s:.0f} ms)\n"
        f"{'nodes':>6}{'rounds':>8}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'real time':>11}"
    )


def format_scale_row(r: ScaleRow) -> str:
    return (
        f"{r.nodes:>6}{r.rounds:>8}{r.p50_ms:>9.1f}{r.p99_ms:>9.1f}{r.max_ms:>9.1f}"
        f"{'yes' if r.realtime else 'no':>11}"
    )


def long_batch_bench(
    hours: float, config: EstimatorConfig, seed: int = 1
) -> tuple[float, float, int]:
    """Seconds to simulate and seconds to smooth `hours` of the nine-node testbed."""
    start = time.perf_counter()
    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=3600.0 * hours))
    sim_s = time.perf_counter() - start
    run = run_method("fgloc-batch", sim.records, config)
    return sim_s, run.wall_s, len(sim.records)
