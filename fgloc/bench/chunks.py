"""`fgloc bench chunks`: the offline smoother over one simulated log, whole and in chunks (one
and several worker processes), side by side in one run: wall time, hours of log per minute,
and the horizontal median error and in95 per class."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.chunked import ChunkedSmoother
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.pipeline.loop import SYSTEMS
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
        smoother = (
            BatchSmoother(config, plugins=SYSTEMS)
            if chunked is None
            else ChunkedSmoother(chunked, plugins=SYSTEMS)
        )
        estimates = smoother.smooth(sim.records).estimates
        wall = time.perf_counter() - start
        result = evaluate(estimates, sim.truth, span)
        rows.append(
            ChunkRow(
                label,
                wall,
                duration_s,
                {g: float(np.median(e)) for g, e in result.errors_h.items()},
                {g: float(np.mean(result.nees_h[g] < CHI2_95[2])) for g in result.nees_h},
            )
        )
        log(f"  {label:<20} {wall:7.1f} s")
    return rows


def format_chunks(rows: list[ChunkRow], chunk_s: float, overlap_s: float) -> str:
    head = f"{'run':<20}{'wall s':>8}{'h log/min':>10}" + "".join(f"{g[:12]:>14}" for g in GROUPS)
    out = [
        f"batch smoothing, whole log vs chunks of {chunk_s:g} s (+{overlap_s:g} s either side)",
        "per class: horizontal median error m / share inside the 95 % ellipse",
        head,
        "-" * len(head),
    ]
    for r in rows:
        cells = "".join(
            f"{r.median_m[g]:>8.3f}/{100 * r.in95[g]:>4.0f}%" if g in r.median_m else f"{'-':>14}"
            for g in GROUPS
        )
        rate = (r.log_s / 3600.0) / (r.wall_s / 60.0)
        out.append(f"{r.label:<20}{r.wall_s:>8.1f}{rate:>10.3f}{cells}")
    return "\n".join(out)
