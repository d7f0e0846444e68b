"""`fgloc bench chunks`: the offline smoother over one simulated log, whole and in chunks (one
and several worker processes), side by side in one run: wall time, hours of log per minute,
and the horizontal median error and in95 per class."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from fgloc.bench.harness import Col, class_scores, median_in95, table
from fgloc.core.config import EstimatorConfig
from fgloc.eval.metrics import evaluate
from fgloc.pipeline.loop import make_smoother
from fgloc.sim.trackio import TrackioScenario, simulate_trackio

GROUPS = ("hop1-static", "hop1-walking", "hop2-static", "hop2-walking", "uav")


@dataclass
class ChunkRow:
    label: str
    wall_s: float
    log_s: float
    median_m: dict[str, float]
    in95: dict[str, float]


def chunk_bench(
    duration_s: float,
    seed: int,
    radio: str,
    chunk_s: float,
    overlap_s: float,
    workers: Sequence[int],
    config: EstimatorConfig,
    whole: bool = True,
    log: Callable[[str], None] = print,
) -> list[ChunkRow]:
    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=radio))
    span = (sim.scenario.t0_s, sim.scenario.t0_s + duration_s)
    runs: list[tuple[str, EstimatorConfig | None]] = [("whole log", None)] if whole else []
    for n in workers:
        update = {"chunk_s": chunk_s, "overlap_s": overlap_s, "workers": n}
        batch = config.batch.model_copy(update=update)
        runs.append(
            (
                f"chunks, {n} worker{'s' if n > 1 else ''}",
                config.model_copy(update={"batch": batch}),
            )
        )
    rows = []
    for label, chunked in runs:
        start = time.perf_counter()
        smoother = make_smoother(config) if chunked is None else make_smoother(chunked, True)
        estimates = smoother.smooth(sim.records).estimates
        wall = time.perf_counter() - start
        result = evaluate(estimates, sim.truth, span)
        median, in95 = class_scores(result, {g: (g,) for g in result.errors_h})
        rows.append(ChunkRow(label, wall, duration_s, median, in95))
        log(f"  {label:<20} {wall:7.1f} s")
    return rows


def format_chunks(rows: list[ChunkRow], chunk_s: float, overlap_s: float) -> str:
    columns = [Col("run", 20, align="<"), Col("wall s", 8, ".1f"), Col("h log/min", 10, ".3f")]
    columns += [Col(g[:12], 14) for g in GROUPS]
    lines = [
        [
            r.label,
            r.wall_s,
            (r.log_s / 3600.0) / (r.wall_s / 60.0),
            *(
                median_in95(r.median_m[g], r.in95[g], 3) if g in r.median_m else None
                for g in GROUPS
            ),
        ]
        for r in rows
    ]
    title = [
        f"batch smoothing, whole log vs chunks of {chunk_s:g} s (+{overlap_s:g} s either side)",
        "per class: horizontal median error m / share inside the 95 % ellipse",
    ]
    return table(columns, lines, title=title)
