"""`fgloc bench uav`: the UAV alone, from its ground beacons and GPS (every range to an indoor
node and every height left out), smoothed with the GPS error as a random walk and as a
Gauss-Markov process (`fix.bias_tau_s`), side by side: the UAV's horizontal median error and
its covariance consistency (share inside the 95 % ellipse, mean NEES), per seed."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Range, Record
from fgloc.estimator.batch import BatchSmoother
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import UAV_ID, TrackioScenario, simulate_trackio


@dataclass
class UavRow:
    seed: int
    model: str
    median_m: float
    in95: float
    nees: float


def uav_only(records: Sequence[Record]) -> list[Record]:
    """The records that localise the UAV by itself: anchors, its fixes, its beacon ranges."""

    def keep(r: Record) -> bool:
        if isinstance(r, Altitude):
            return False
        if isinstance(r, Range):
            return UAV_ID in (r.a, r.b) and any(n.startswith("beacon") for n in (r.a, r.b))
        return True

    return [r for r in records if keep(r)]


def uav_bench(
    seeds: Sequence[int],
    duration_s: float,
    radio: str,
    tau_s: float,
    config: EstimatorConfig,
    log: Callable[[str], None] = print,
) -> list[UavRow]:
    models = {"random walk": 0.0, f"Gauss-Markov {tau_s:g} s": tau_s}
    rows = []
    for seed in seeds:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=radio))
        span = (sim.scenario.t0_s, sim.scenario.t0_s + duration_s)
        records = uav_only(sim.records)
        for name, tau in models.items():
            fix = config.fix.model_copy(update={"bias_tau_s": tau})
            result = BatchSmoother(config.model_copy(update={"fix": fix}), plugins=SYSTEMS).smooth(
                records
            )
            ev = evaluate(result.estimates, sim.truth, span)
            nees = ev.nees_h[UAV_ID]
            rows.append(
                UavRow(
                    seed,
                    name,
                    float(np.median(ev.errors_h[UAV_ID])),
                    float(np.mean(nees < CHI2_95[2])),
                    float(np.mean(nees)),
                )
            )
            log(f"  seed {seed} {name}")
    return rows


def format_uav(rows: list[UavRow], radio: str) -> str:
    out = [
        f"the UAV from its beacons and GPS alone, batch, radio '{radio}'",
        f"{'seed':<6}{'GPS error model':<22}{'h median m':>11}{'in95':>8}{'NEES':>7}",
    ]
    out += [
        f"{r.seed:<6}{r.model:<22}{r.median_m:>11.2f}{100 * r.in95:>7.0f}%{r.nees:>7.2f}"
        for r in rows
    ]
    return "\n".join(out)
