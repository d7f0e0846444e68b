"""Accuracy gates: short runs of every system against the medians stored in
`tests/baselines/accuracy.json` (measured on the commit that last wrote them).

A gate fails when a median gets worse than its stored value by more than TOLERANCE (a
regression) or better by more than it (then the stored value is stale: rewrite the file with
`FGLOC_WRITE_BASELINES=1 pytest -m accuracy` and say why in the commit). The estimates are
deterministic, so on an unchanged estimator the medians equal the stored ones; the
tolerance is for the last bits of a different BLAS or CPU.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Truth
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import run_batch, run_online
from fgloc.sim.locate3d import small_scenario
from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.systems.locate3d.network import solve_network

pytestmark = pytest.mark.accuracy

BASELINES = Path(__file__).parent / "baselines" / "accuracy.json"
TOLERANCE = 0.05  # relative, either way
WRITE = os.environ.get("FGLOC_WRITE_BASELINES") == "1"


def _medians(estimates: list[Estimate], truth: list[Truth]) -> dict[str, float]:
    result = evaluate(estimates, truth)
    return {c.group: round(float(c.h_median), 6) for c in result.classes if c.estimates}


def _trackio(batch: bool) -> dict[str, float]:
    sim = simulate_trackio(TrackioScenario(seed=1, duration_s=20.0, radio="typical"))
    report = ReadReport(source="simulated")
    run = run_batch if batch else run_online
    kwargs = {"progress": False} if batch else {"keep_estimates": True}
    summary = run(sim.records, EstimatorConfig(), report, **kwargs)  # type: ignore[operator]
    return _medians(summary.estimates, sim.truth)


def _pnploc() -> dict[str, float]:
    sim = simulate_pnploc(PnplocScenario(seed=1, duration_s=20.0, radio="typical"))
    summary = run_online(
        sim.overheard, EstimatorConfig(), ReadReport(source="simulated"), keep_estimates=True
    )
    return _medians(summary.estimates, sim.truth)


def _locate3d() -> dict[str, float]:
    sim = small_scenario(seed=1, profile="typical")
    result = solve_network(sim.records)
    return _medians(result.estimates, sim.truth)


GATES: dict[str, Callable[[], dict[str, float]]] = {
    "trackio-online": lambda: _trackio(batch=False),
    "trackio-batch": lambda: _trackio(batch=True),
    "pnploc-online": _pnploc,
    "locate3d-network": _locate3d,
}


@pytest.mark.parametrize("gate", sorted(GATES))
def test_medians_hold_against_the_stored_baseline(gate: str) -> None:
    medians = GATES[gate]()
    assert medians and all(math.isfinite(v) for v in medians.values()), medians
    stored = json.loads(BASELINES.read_text()) if BASELINES.exists() else {}
    if WRITE:
        stored[gate] = medians
        BASELINES.write_text(json.dumps(stored, indent=2, sort_keys=True) + "\n")
        return
    assert gate in stored, f"no stored baseline for {gate}: FGLOC_WRITE_BASELINES=1"
    assert sorted(medians) == sorted(stored[gate]), (medians, stored[gate])
    for group, value in medians.items():
        ref = stored[gate][group]
        ratio = value / ref if ref > 0 else np.inf
        assert ratio <= 1 + TOLERANCE, f"{gate} {group}: {value:.3f} m, stored {ref:.3f} m"
        assert ratio >= 1 - TOLERANCE, (
            f"{gate} {group}: {value:.3f} m, better than the stored {ref:.3f} m: "
            "rewrite the baselines (FGLOC_WRITE_BASELINES=1) and say why"
        )
