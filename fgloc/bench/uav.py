"""`fgloc bench uav`: the UAV alone, from its ground beacons and GPS (every range to an indoor
node and every height left out), smoothed with the GPS error as a random walk and as a
Gauss-Markov process (`fix.bias_tau_s`), side by side: the UAV's horizontal median error and
its covariance consistency (share inside the 95 % ellipse, mean NEES), per seed."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.bench.harness import Col, grid, table
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Range, Record
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.pipeline.loop import make_smoother
from fgloc.sim.trackio import UAV_ID, SimOutput, TrackioScenario, simulate_trackio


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

    def simulate(radio: str, seed: int) -> SimOutput:
        return simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=radio))

    def run(name: str, sim: SimOutput) -> UavRow:
        span = (sim.scenario.t0_s, sim.scenario.t0_s + duration_s)
        fix = config.fix.model_copy(update={"bias_tau_s": models[name]})
        smoother = make_smoother(config.model_copy(update={"fix": fix}))
        ev = evaluate(smoother.smooth(uav_only(sim.records)).estimates, sim.truth, span)
        nees = ev.nees_h[UAV_ID]
        return UavRow(
            sim.scenario.seed,
            name,
            float(np.median(ev.errors_h[UAV_ID])),
            float(np.mean(nees < CHI2_95[2])),
            float(np.mean(nees)),
        )

    rows = []
    for cell in grid([radio], seeds, list(models), simulate, run):
        rows.append(cell.result)
        log(f"  seed {cell.seed} {cell.method}")
    return rows


def format_uav(rows: list[UavRow], radio: str) -> str:
    columns = [
        Col("seed", 6, align="<"),
        Col("GPS error model", 22, align="<"),
        Col("h median m", 11, ".2f"),
        Col("in95", 8, lambda v: f"{100 * v:.0f}%"),
        Col("NEES", 7, ".2f"),
    ]
    lines = [[r.seed, r.model, r.median_m, r.in95, r.nees] for r in rows]
    title = [f"the UAV from its beacons and GPS alone, batch, radio '{radio}'"]
    return table(columns, lines, title=title, rule=False)
