"""`fgloc bench speed`: the batch smoother's speed targets (issue 25) in one table, each run
beside its physical floor.

Per log length of the nine-node testbed (typical radio) and per causal pass (the window,
`batch.causal_lag_s`, and, for logs up to `whole_max_s`, iSAM2 over the whole history):
wall time, hours of log per minute, records per second over the first and the last tenth of
the log's records (a cost that grows with the history shows as end/start below 1), and the
floor: one Levenberg-Marquardt solve of the same final graph, from the same start, by plain
GTSAM (no fgloc logic: no frontend, no re-weighing, no marginals), so `x floor` is what
fgloc's own code costs. Accuracy per class (horizontal median, share inside the 95 %
ellipse) shows that a faster pass is not a worse one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgloc.bench.harness import Col, class_scores, median_in95, table
from fgloc.bench.trackio import CLASSES
from fgloc.core.config import EstimatorConfig
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.refine import lm_solve
from fgloc.eval.metrics import evaluate
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import TrackioScenario, simulate_trackio

TENTH = 0.1  # the share of the log's records the start and end rates are taken over


@dataclass
class BatchSpeedRow:
    log_s: float
    causal: str  # "window 10 s" or "whole history"
    records: int
    wall_s: float
    start_rate: float  # records/s over the first tenth of the records
    end_rate: float  # and over the last tenth
    floor_s: float  # one plain-GTSAM LM solve of the final graph
    stages_s: dict[str, float] = field(default_factory=dict)  # the smoother's own split
    median_m: dict[str, float] = field(default_factory=dict)
    in95: dict[str, float] = field(default_factory=dict)

    @property
    def hours_per_minute(self) -> float:
        return (self.log_s / 3600.0) / (self.wall_s / 60.0)


class _Clock:
    """The progress callback: when each count of records was reached."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.done: list[int] = []

    def __call__(self, n: int) -> None:
        self.times.append(time.perf_counter())
        self.done.append((self.done[-1] if self.done else 0) + n)

    def rates(self) -> tuple[float, float]:
        """Records per second over the first and the last tenth of the records."""
        done, times = np.asarray(self.done, float), np.asarray(self.times)
        if len(done) < 3:
            return float("nan"), float("nan")
        total = done[-1]

        def rate(lo: float, hi: float) -> float:
            i, j = np.searchsorted(done, [lo, hi])
            j = min(int(j), len(done) - 1)
            i = min(int(i), j - 1)
            return float((done[j] - done[i]) / max(times[j] - times[i], 1e-9))

        return rate(0.0, TENTH * total), rate((1.0 - TENTH) * total, total)


def plain_gtsam_floor(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> float:
    """Seconds for one LM solve of `graph` from `start` (the final solve's, `lm_solve`)."""
    t0 = time.perf_counter()
    lm_solve(graph, start)
    return time.perf_counter() - t0


def batch_speed_bench(
    durations_s: Sequence[float],
    config: EstimatorConfig,
    whole_max_s: float,
    seed: int = 1,
    log: Callable[[str], None] = print,
) -> list[BatchSpeedRow]:
    """The whole-log smoother on each log length: with the configured causal window, and
    with iSAM2 over the whole history where the log is at most `whole_max_s` long."""
    rows = []
    for duration in durations_s:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration))
        span = (sim.scenario.t0_s, sim.scenario.t0_s + duration)
        lags = [config.batch.causal_lag_s] + ([0.0] if duration <= whole_max_s else [])
        for lag in dict.fromkeys(lags):
            cfg = config.model_copy(
                update={"batch": config.batch.model_copy(update={"causal_lag_s": lag})}
            )
            smoother = BatchSmoother(cfg, plugins=SYSTEMS)
            clock = _Clock()
            t0 = time.perf_counter()
            result = smoother.smooth(sim.records, progress=clock)
            wall = time.perf_counter() - t0
            graph, start = smoother.final_graph()
            floor = plain_gtsam_floor(graph, start) if graph.size() else float("nan")
            start_rate, end_rate = clock.rates()
            median, in95 = class_scores(evaluate(result.estimates, sim.truth, span), CLASSES)
            causal = f"window {lag:g} s" if lag > 0 else "whole history"
            rows.append(
                BatchSpeedRow(
                    duration,
                    causal,
                    len(sim.records),
                    wall,
                    start_rate,
                    end_rate,
                    floor,
                    dict(result.timing),
                    median,
                    in95,
                )
            )
            log(f"  {duration:g} s log, {causal}: {wall:.1f} s (floor {floor:.1f} s)")
    return rows


def format_batch_speed(rows: list[BatchSpeedRow]) -> str:
    classes = [c for c in CLASSES if c != "uav"]
    columns = [
        Col("log s", 7, ".0f"),
        Col("causal pass", 15, align="<", before="  "),
        Col("records", 9),
        Col("wall s", 8, ".1f"),
        Col("h log/min", 10, ".3f"),
        Col("rec/s start", 12, ".0f"),
        Col("rec/s end", 10, ".0f"),
        Col("end/start", 10, ".2f"),
        Col("floor s", 8, ".1f"),
        Col("x floor", 8, ".1f"),
        Col("causal s", 9, ".1f"),
        Col("solve s", 8, ".1f"),
        Col("marg s", 8, ".1f"),
        *(Col(c, 12) for c in classes),
    ]
    lines = [
        [
            r.log_s,
            r.causal,
            r.records,
            r.wall_s,
            r.hours_per_minute,
            r.start_rate,
            r.end_rate,
            r.end_rate / r.start_rate,
            r.floor_s,
            r.wall_s / r.floor_s,
            r.stages_s.get("causal pass"),
            r.stages_s.get("final solve"),
            r.stages_s.get("marginals"),
            *(
                median_in95(r.median_m[c], r.in95[c], 2) if c in r.median_m else None
                for c in classes
            ),
        ]
        for r in rows
    ]
    title = [
        "batch smoothing of the nine-node testbed, whole log (targets: 2 h in <= 60 s, "
        "30 min in <= 15 s, rec/s end within 20 % of start, <= 3x the floor)",
        "floor: one plain-GTSAM LM solve of the same final graph from the same start; "
        "the smoother's time split: causal pass, final solve (LM, re-weighing), marginals",
        "per class: horizontal median m / share inside the 95 % ellipse",
    ]
    return table(columns, lines, title=title)
