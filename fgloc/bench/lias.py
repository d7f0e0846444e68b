"""`fgloc bench lias`: the real LIAS trolley (three tags on one rigid body, eight anchors in one
plane) smoothed as a body, with range calibration in the graph and without, in one run.

The data: Jiang et al., ICRA 2023 (arXiv 2209.06779), MIT licence; `fgloc import lias`
converts it (datasets/lias holds the fast and mid runs so converted). Per run and variant:
the body's horizontal error (median, p90), its heading error, the share of truths inside
the 95 % ellipse, and the time the smoother took. The variants:

- `calibrated`: bias per anchor, per tag and per link in the graph, sigmas' scales fitted;
- `declared`: the same with the declared sigmas as they are (`batch.noise_scales: false`);
- `uncalibrated`: no range bias (`body.calibrate: false`), sigmas' scales fitted;
- `online`: `fgloc track`'s joint engine, round by round (biases in its window, declared
  sigmas): one estimate a round.

The heading of the motion-capture body frame and the frame of the tags' published offsets
differ by a constant (the bench prints the mean signed heading error beside the median so it
shows); nothing is fitted to the truth.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Estimate, Truth

RUNS = ("mid", "fast")
VARIANTS = ("calibrated", "declared", "uncalibrated", "online")


@dataclass(frozen=True)
class LiasRow:
    run: str
    variant: str
    median_m: float
    p90_m: float
    heading_median_deg: float
    heading_mean_deg: float  # signed: the frames' constant offset shows here
    in95: float
    seconds: float


def variant_config(config: EstimatorConfig, variant: str) -> EstimatorConfig:
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}: choose from {', '.join(VARIANTS)}")
    batch = config.batch.model_copy(update={"noise_scales": variant not in ("declared", "online")})
    body = config.body.model_copy(update={"calibrate": variant != "uncalibrated"})
    return config.model_copy(update={"batch": batch, "body": body})


def lias_bench(
    data_dir: Path,
    config: EstimatorConfig,
    runs: Sequence[str] = RUNS,
    variants: Sequence[str] = VARIANTS,
    say: Callable[[str], None] | None = None,
) -> list[LiasRow]:
    from fgloc.bench.harness import track_joint
    from fgloc.estimator.bodies import smooth_bodies
    from fgloc.eval.metrics import evaluate
    from fgloc.io.logformat import read_log

    rows = []
    for run in runs:
        folder = data_dir / run
        records, _ = read_log(folder / "log.jsonl.gz", strict=True)
        truth, _ = read_log(folder / "truth.jsonl.gz", strict=True)
        for variant in variants:
            cfg = variant_config(config, variant)
            started = time.perf_counter()
            if variant == "online":
                estimates, _ = track_joint(records, cfg)
            else:
                _, results = smooth_bodies(records, cfg, Counter())
                estimates = [e for r in results for e in r.estimates]
            seconds = time.perf_counter() - started
            stats = evaluate(estimates, truth, None).by_group()["body"]  # type: ignore[arg-type]
            row = LiasRow(
                run,
                variant,
                stats.h_median,
                stats.h_p90,
                stats.heading_median_deg,
                mean_heading_error_deg(estimates, [t for t in truth if isinstance(t, Truth)]),
                stats.in95_h,
                seconds,
            )
            rows.append(row)
            if say is not None:
                say(format_rows([row], header=not rows[:-1]))
    return rows


def mean_heading_error_deg(estimates: Sequence[Estimate], truth: Sequence[Truth]) -> float:
    """The mean signed heading error (estimate minus truth, truth interpolated), degrees."""
    with_yaw = sorted((t for t in truth if t.yaw is not None), key=lambda t: t.t)
    if not with_yaw:
        return math.nan
    tt = np.array([t.t for t in with_yaw])
    yaw = np.unwrap(np.array([t.yaw for t in with_yaw], dtype=float))
    inside = [e for e in estimates if e.yaw is not None and tt[0] <= e.t <= tt[-1]]
    if not inside:
        return math.nan
    at = np.interp([e.t for e in inside], tt, yaw)
    diff = np.angle(np.exp(1j * (np.array([e.yaw for e in inside]) - at)))
    return float(np.degrees(np.mean(diff)))


def format_rows(rows: Sequence[LiasRow], header: bool = True) -> str:
    out = []
    if header:
        out.append(
            "run   variant        median m  p90 m  heading med  mean deg   in95   time s\n"
            + "-" * 76
        )
    for r in rows:
        out.append(
            f"{r.run:5s} {r.variant:13s} {r.median_m:9.3f} {r.p90_m:6.3f} "
            f"{r.heading_median_deg:12.2f} {r.heading_mean_deg:9.2f} {100 * r.in95:5.1f}% "
            f"{r.seconds:8.1f}"
        )
    return "\n".join(out)
