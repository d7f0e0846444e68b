"""`fgloc bench drone`: a drone among four anchors at about one height (or on a line), each
range long by its anchor's unknown antenna delay (`fgloc.sim.drone`), smoothed by
`fgloc smooth` under several variants, side by side in one run.

Per layout, radio (a profile or a noise family, `fgloc.world.noise`) and variant, pooled
over the seeds: the 3-D error (median, p90), the height error's median (signed: a common
bias read as height shows here), the share of estimates below the floor, the share of
truths inside the 95 % ellipsoid, how many runs were reported ambiguous, and the time. The
variants:

- `fgloc`: the default (`fgloc.estimator.anchored`: biases and the NLOS mixture in the
  graph, the mirror carried, the region's heights a constraint);
- `huber`: the same with a Huber kernel for the NLOS mixture (`anchored.nlos: false`);
- `uncalibrated`: no range biases (`anchored.calibrate: false`);
- `no-region`: the default on the log without its `region` record (what is left is the
  mirror: ambiguous, and the covariance must hold both sides);
- `round-by-round`: the smoother these nodes had before (`anchored.enabled: false`).

Tuned on: seed 1, `typical`, the floor layout (the starts' common biases, the mixture's
rounds). Report on the others; `heldout` seeds >= 117 were never looked at while tuning.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Estimate, Region, Truth

VARIANTS = ("fgloc", "huber", "uncalibrated", "no-region", "round-by-round")
BENCH_SEEDS = (117, 118, 119)


@dataclass(frozen=True)
class DroneRow:
    layout: str
    radio: str
    variant: str
    runs: int
    median_m: float
    p90_m: float
    dz_median_m: float
    below_floor: float
    in95: float
    ambiguous: int
    seconds: float


def variant_config(config: EstimatorConfig, variant: str) -> EstimatorConfig:
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}: choose from {', '.join(VARIANTS)}")
    update = {
        "huber": {"nlos": False},
        "uncalibrated": {"calibrate": False},
        "round-by-round": {"enabled": False},
    }.get(variant, {})
    return config.model_copy(update={"anchored": config.anchored.model_copy(update=update)})


def drone_bench(
    config: EstimatorConfig,
    layouts: Sequence[str],
    radios: Sequence[str],
    seeds: Sequence[int] = BENCH_SEEDS,
    variants: Sequence[str] = VARIANTS,
    duration_s: float = 120.0,
    say: Callable[[str], None] | None = None,
) -> list[DroneRow]:
    from fgloc.estimator.batch import BatchSmoother
    from fgloc.pipeline.loop import SYSTEMS
    from fgloc.sim.drone import DroneScenario, simulate_drone

    rows: list[DroneRow] = []
    for layout in layouts:
        for radio in radios:
            runs = [
                simulate_drone(
                    DroneScenario(seed=s, duration_s=duration_s, layout=layout, radio=radio)
                )
                for s in seeds
            ]
            for variant in variants:
                cfg = variant_config(config, variant)
                errors, dz, below, inside, ambiguous, seconds = [], [], [], [], 0, 0.0
                for run in runs:
                    records = run.records
                    if variant == "no-region":
                        records = [r for r in records if not isinstance(r, Region)]
                    started = time.perf_counter()
                    result = BatchSmoother(cfg, plugins=SYSTEMS).smooth(records)
                    seconds += time.perf_counter() - started
                    e, z, b, i = _scores(result.estimates, run.truth)
                    errors.append(e)
                    dz.append(z)
                    below.append(b)
                    inside.append(i)
                    ambiguous += any(s.ambiguous for s in result.status if s.node_id == "drone")
                row = DroneRow(
                    layout,
                    radio,
                    variant,
                    len(runs),
                    _pct(errors, 50),
                    _pct(errors, 90),
                    _pct(dz, 50),
                    float(np.mean(np.concatenate(below))) if below else float("nan"),
                    float(np.mean(np.concatenate(inside))) if inside else float("nan"),
                    ambiguous,
                    seconds,
                )
                rows.append(row)
                if say is not None:
                    say(format_rows([row], header=len(rows) == 1))
    return rows


def _scores(
    estimates: Sequence[Estimate], truth: Sequence[Truth]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per estimate of the drone within its truth's time: the 3-D error, the height error,
    whether it is below the floor (by more than FLOOR_SLACK_M: a state held at the floor by
    its prior sits within a millimetre or two of it), whether the truth is inside its 95 %
    ellipsoid (False without a covariance)."""
    tt = np.array([t.t for t in truth])
    tp = np.array([t.xyz for t in truth], dtype=float)
    mine = [e for e in estimates if e.id == "drone" and tt[0] <= e.t <= tt[-1]]
    if not mine:
        empty = np.zeros(0)
        return empty, empty, empty.astype(bool), empty.astype(bool)
    et = np.array([e.t for e in mine])
    ep = np.array([e.xyz for e in mine], dtype=float)
    true = np.column_stack([np.interp(et, tt, tp[:, k]) for k in range(3)])
    diff = ep - true
    inside = np.zeros(len(mine), dtype=bool)
    for k, e in enumerate(mine):
        if e.cov is not None:
            cov = np.asarray(e.cov, dtype=float).reshape(3, 3)
            try:
                inside[k] = float(diff[k] @ np.linalg.solve(cov, diff[k])) <= CHI2_95_3D
            except np.linalg.LinAlgError:
                inside[k] = False
    return np.linalg.norm(diff, axis=1), diff[:, 2], ep[:, 2] < -FLOOR_SLACK_M, inside


CHI2_95_3D = 7.814728
FLOOR_SLACK_M = 0.01  # below the floor: further than this (the bound's prior is 1 mm)


def _pct(parts: list[np.ndarray], q: float) -> float:
    joined = np.concatenate(parts) if parts else np.zeros(0)
    return float(np.percentile(joined, q)) if len(joined) else float("nan")


def format_rows(rows: Sequence[DroneRow], header: bool = True) -> str:
    out = []
    if header:
        out.append(
            "layout   radio                    variant         runs  3d med  3d p90  dz med"
            "  below  in95 3d  ambig  time s\n" + "-" * 107
        )
    for r in rows:
        out.append(
            f"{r.layout:8s} {r.radio:24s} {r.variant:15s} {r.runs:4d} {r.median_m:7.2f} "
            f"{r.p90_m:7.2f} {r.dz_median_m:+7.2f} {100 * r.below_floor:5.1f}% "
            f"{100 * r.in95:6.1f}% {r.ambiguous:6d} {r.seconds:7.1f}"
        )
    return "\n".join(out)
