"""`fgloc bench scale`: the online tracker against the number of nodes, side by side in one run:
the joint graph (up to `joint_max` nodes: beyond, it is far slower than real time) and the
decoupled engine in one process and in several. Per run: per-round latency p50/p99, the
real-time factor (log seconds per second of computing), peak memory of every process
involved, and accuracy per class (horizontal median error and share inside the 95 %
ellipse). Then the batch smoother's throughput on the nine-node testbed, in chunks, at 1 and
more worker processes (hours of log per minute).

Each node count is `scaled_scenario(n)`: floors of 18 nodes, one UAV each."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgloc.bench.trackio import CLASSES
from fgloc.core.config import EstimatorConfig
from fgloc.estimator.chunked import ChunkedSmoother
from fgloc.estimator.decoupled import DecoupledTracker
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.pipeline.distributed import Engine
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import SimOutput, scaled_scenario, simulate_trackio

WARMUP_S = 3.0  # rounds before this are start-up (entry solves), left out of the latencies


@dataclass
class OnlineScaleRow:
    nodes: int
    engine: str
    workers: int
    graphs: int
    p50_ms: float
    p99_ms: float
    realtime_factor: float
    memory_mb: float
    median_m: dict[str, float]
    in95: dict[str, float]


@dataclass
class BatchScaleRow:
    workers: int
    log_s: float
    wall_s: float

    @property
    def hours_per_minute(self) -> float:
        return (self.log_s / 3600.0) / (self.wall_s / 60.0)


def online_scale_bench(
    node_counts: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    workers: Sequence[int],
    joint_max: int,
    seed: int = 1,
    log: Callable[[str], None] = print,
) -> list[OnlineScaleRow]:
    rows = []
    for n in node_counts:
        sim = simulate_trackio(scaled_scenario(n, seed=seed, duration_s=duration_s))
        runs = [("joint", 1)] if n <= joint_max else []
        runs += [("decoupled", w) for w in workers]
        for engine, w in runs:
            row = _online_run(sim, n, engine, w, config)
            rows.append(row)
            log(f"  {n} nodes, {engine}, {w} worker(s): p99 {row.p99_ms:.0f} ms")
    return rows


def _online_run(
    sim: SimOutput, n: int, engine: str, workers: int, config: EstimatorConfig
) -> OnlineScaleRow:
    online = config.online.model_copy(update={"engine": engine, "workers": workers})
    cfg = config.model_copy(update={"online": online})
    rss_before = _rss_mb([os.getpid()])
    tracker = (
        DecoupledTracker(cfg, plugins=SYSTEMS)
        if engine == "decoupled"
        else OnlineTracker(cfg, plugins=SYSTEMS)
    )
    estimates, latency, peak = [], [], 0.0
    period = cfg.online.round_period_s
    try:
        for k, rnd in enumerate(iter_rounds(sim.records, period)):
            result = tracker.update(rnd)
            estimates += result.estimates
            latency.append(result.latency_s)
            if k % 60 == 0:
                peak = max(peak, _rss_mb(_pids(tracker)) - rss_before)
        graphs = tracker.counts().get("graphs: node shards", 0) + tracker.counts().get(
            "graphs: UAV", 0
        )
    finally:
        if isinstance(tracker, DecoupledTracker):
            tracker.close()
    span = (sim.scenario.t0_s, sim.scenario.t0_s + sim.scenario.duration_s)
    result_ev = evaluate(estimates, sim.truth, span)
    lat_ms = 1e3 * np.asarray(latency[int(WARMUP_S / period) :])
    p50, p99 = np.percentile(lat_ms, [50, 99])
    median, in95 = {}, {}
    for name, groups in CLASSES.items():
        errs = [result_ev.errors_h[g] for g in groups if g in result_ev.errors_h]
        nees = [result_ev.nees_h[g] for g in groups if g in result_ev.nees_h]
        if errs:
            median[name] = float(np.median(np.concatenate(errs)))
            in95[name] = float(np.mean(np.concatenate(nees) < CHI2_95[2]))
    return OnlineScaleRow(
        n,
        engine,
        workers,
        max(graphs, 1),
        float(p50),
        float(p99),
        sim.scenario.duration_s / max(sum(latency), 1e-9),
        peak,
        median,
        in95,
    )


def _pids(tracker: OnlineTracker | DecoupledTracker) -> list[int]:
    procs = getattr(getattr(tracker, "pool", None), "_procs", [])
    return [os.getpid(), *(p.pid for p in procs if p.pid is not None)]


def _rss_mb(pids: Sequence[int]) -> float:
    """Resident memory of these processes (MB), from /proc (0 where it cannot be read)."""
    total = 0.0
    for pid in pids:
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            continue
        for line in status.splitlines():
            if line.startswith("VmRSS:"):
                total += float(line.split()[1]) / 1024.0
    return total


def batch_scale_bench(
    duration_s: float,
    config: EstimatorConfig,
    workers: Sequence[int],
    seed: int = 1,
    log: Callable[[str], None] = print,
) -> list[BatchScaleRow]:
    """The chunked batch over one log of the nine-node testbed, at each worker count."""
    sim = simulate_trackio(scaled_scenario(9, seed=seed, duration_s=duration_s))
    rows = []
    for w in workers:
        batch = config.batch.model_copy(
            update={"chunk_s": config.batch.chunk_s or 60.0, "workers": w}
        )
        start = time.perf_counter()
        ChunkedSmoother(config.model_copy(update={"batch": batch}), plugins=SYSTEMS).smooth(
            sim.records
        )
        rows.append(BatchScaleRow(w, duration_s, time.perf_counter() - start))
        log(f"  batch, {w} worker(s): {rows[-1].wall_s:.1f} s")
    return rows


def format_online_scale(rows: list[OnlineScaleRow], period_s: float) -> str:
    head = (
        f"{'nodes':>6} {'engine':<10}{'workers':>8}{'graphs':>7}{'p50 ms':>8}{'p99 ms':>8}"
        f"{'x real':>8}{'mem MB':>8}" + "".join(f"{c:>13}" for c in CLASSES)
    )
    out = [
        f"online tracking against node count (real time: p99 < {1e3 * period_s:.0f} ms; "
        "x real: log seconds per second of computing)",
        "per class: horizontal median error m / share inside the 95 % ellipse",
        head,
        "-" * len(head),
    ]
    for r in rows:
        cells = "".join(
            f"{r.median_m[c]:>7.2f}/{100 * r.in95[c]:>4.0f}%" if c in r.median_m else f"{'-':>13}"
            for c in CLASSES
        )
        out.append(
            f"{r.nodes:>6} {r.engine:<10}{r.workers:>8}{r.graphs:>7}{r.p50_ms:>8.1f}"
            f"{r.p99_ms:>8.1f}{r.realtime_factor:>8.2f}{r.memory_mb:>8.0f}{cells}"
        )
    return "\n".join(out)


def format_batch_scale(rows: list[BatchScaleRow], chunk_s: float) -> str:
    out = [
        f"batch smoothing of the nine-node testbed in chunks of {chunk_s:g} s",
        f"{'workers':>8}{'log s':>8}{'wall s':>8}{'h log/min':>11}",
    ]
    out += [
        f"{r.workers:>8}{r.log_s:>8.0f}{r.wall_s:>8.1f}{r.hours_per_minute:>11.3f}" for r in rows
    ]
    return "\n".join(out)


@dataclass
class ManyLogsRow:
    engine: str
    logs: int
    finished: int
    wall_s: float


def many_logs_bench(
    count: int,
    duration_s: float,
    config: EstimatorConfig,
    work_dir: Path,
    engines: Sequence[Engine] = ("local", "ray"),
    address: str | None = None,
    log: Callable[[str], None] = print,
) -> list[ManyLogsRow]:
    """`count` simulated logs (seeds 1..count) smoothed one after the other and as Ray tasks,
    side by side; the logs are written to `work_dir` first (not timed)."""
    from fgloc.io.logformat import write_log
    from fgloc.pipeline.distributed import smooth_logs

    paths = []
    for seed in range(1, count + 1):
        path = work_dir / "logs" / f"seed{seed}.jsonl"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_log(
            path, simulate_trackio(scaled_scenario(9, seed=seed, duration_s=duration_s)).records
        )
        paths.append(path)
    rows = []
    for engine in engines:
        start = time.perf_counter()
        statuses = smooth_logs(paths, work_dir / engine, config, engine, address, progress=False)
        wall = time.perf_counter() - start
        done = sum(s.state == "finished" for s in statuses)
        rows.append(ManyLogsRow(engine, count, done, wall))
        log(f"  {engine}: {done}/{count} logs in {wall:.1f} s")
    return rows


def format_many_logs(rows: list[ManyLogsRow], duration_s: float) -> str:
    out = [
        f"batch smoothing of {rows[0].logs if rows else 0} logs of {duration_s:g} s each",
        f"{'engine':<8}{'finished':>9}{'wall s':>9}{'speed-up':>10}",
    ]
    base = rows[0].wall_s if rows else 1.0
    out += [f"{r.engine:<8}{r.finished:>9}{r.wall_s:>9.1f}{base / r.wall_s:>9.2f}x" for r in rows]
    return "\n".join(out)
