"""`fgloc bench plaza`: the real Plaza logs smoothed under other declared sigmas.

A user converts a dataset with the sigmas they believe in. GTSAM's own Plaza example
declares odometry 0.05 m and 0.01 rad per step and ranges of 1 m; `fgloc import plaza`
declares 2 % of the step (1 mm at least) and the heading rate at standstill; others are ten
times off either way. The smoother fits each measurement type's sigma scale (variance
components, `fgloc.estimator.variance`). This bench prints, per log and declaration, the
vehicle's horizontal error and the share of truths inside the 95 % ellipse, with the scales
fitted and with the declared sigmas as they are (`batch.noise_scales: false`), in one run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Odometry, Range, Record

# declared sigmas: a name -> (odometry m per step, rad per step, range m) set for every record,
# or a factor on the import's own (None: as imported)
DECLARED: dict[str, tuple[float, float, float] | float | None] = {
    "import": None,
    "gtsam": (0.05, 0.01, 1.0),
    "x0.1": 0.1,
    "x10": 10.0,
}
LOGS = ("plaza1", "plaza2")


@dataclass(frozen=True)
class PlazaRow:
    log: str
    declared: str
    noise: str  # "fitted" or "declared"
    median_m: float
    p90_m: float
    rmse_m: float
    in95: float
    seconds: float


def declared_as(records: Sequence[Record], declared: str, range_sigma_m: float) -> list[Record]:
    """The log with its odometry and range sigmas declared as `DECLARED[declared]` says."""
    if declared not in DECLARED:
        raise ConfigError(f"unknown declaration {declared!r}: choose from {sorted(DECLARED)}")
    how = DECLARED[declared]
    if how is None:
        return list(records)
    out: list[Record] = []
    for r in records:
        if isinstance(r, Odometry):
            if isinstance(how, tuple):
                r = replace(r, sigma=how[0], sigma_yaw=how[1])
            else:
                r = replace(r, sigma=_times(r.sigma, how), sigma_yaw=_times(r.sigma_yaw, how))
        elif isinstance(r, Range):
            base = r.sigma if r.sigma is not None else range_sigma_m
            r = replace(r, sigma=how[2] if isinstance(how, tuple) else base * how)
        out.append(r)
    return out


def _times(sigma: Any, factor: float) -> Any:
    """A sigma field (absent, one value or three) times `factor`."""
    if sigma is None:
        return None
    if isinstance(sigma, tuple):
        return tuple(v * factor for v in sigma)
    return sigma * factor


def plaza_bench(
    data_dir: Path,
    config: EstimatorConfig,
    logs: Sequence[str] = LOGS,
    declared: Sequence[str] = tuple(DECLARED),
    say: Callable[[str], None] | None = None,
) -> list[PlazaRow]:
    import time

    from fgloc.estimator.batch import BatchSmoother
    from fgloc.eval.metrics import evaluate
    from fgloc.io.logformat import read_log
    from fgloc.pipeline.loop import SYSTEMS

    rows = []
    for log in logs:
        folder = data_dir / log
        records, _ = read_log(folder / "log.jsonl.gz", strict=True)
        truth, _ = read_log(folder / "truth.jsonl.gz", strict=True)
        for name in declared:
            changed = declared_as(records, name, config.range.sigma_m)
            for noise in ("fitted", "declared"):
                batch = config.batch.model_copy(update={"noise_scales": noise == "fitted"})
                cfg = config.model_copy(update={"batch": batch})
                started = time.perf_counter()
                result = BatchSmoother(cfg, plugins=SYSTEMS).smooth(changed)
                seconds = time.perf_counter() - started
                stats = evaluate(result.estimates, truth, None).by_group()["vehicle"]  # type: ignore[arg-type]
                row = PlazaRow(
                    log,
                    name,
                    noise,
                    stats.h_median,
                    stats.h_p90,
                    stats.h_rmse,
                    stats.in95_h,
                    seconds,
                )
                rows.append(row)
                if say is not None:
                    say(format_rows([row], header=not rows[:-1]))
    return rows


def format_rows(rows: Sequence[PlazaRow], header: bool = True) -> str:
    out = []
    if header:
        out.append(
            "log      declared  sigmas      median m   p90 m  RMSE m   in95   time s\n" + "-" * 72
        )
    for r in rows:
        out.append(
            f"{r.log:8s} {r.declared:9s} {r.noise:9s} {r.median_m:9.2f} {r.p90_m:7.2f} "
            f"{r.rmse_m:7.2f} {100 * r.in95:5.1f}% {r.seconds:8.1f}"
        )
    return "\n".join(out)
