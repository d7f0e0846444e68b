"""`fgloc bench badinput` end to end on short cases: the fault injected, the online tracker
run and watched, and the faulty node (or anchor) reported in its status."""

from __future__ import annotations

import pytest

from fgloc.bench import injections as inj
from fgloc.bench.badinput import STAND_IN, Case, run_case
from fgloc.core.config import load_config
from fgloc.core.records import Record
from fgloc.sim.trackio import UAV_ID, TrackioScenario, simulate_trackio


@pytest.mark.integration  # a 40 s log: 6-15 s
def test_a_beacon_off_its_survey_is_reported_with_its_offset() -> None:
    sim = simulate_trackio(TrackioScenario(seed=2, duration_s=40.0, n_hop1_static=4))
    case = Case(
        "anchor", "beacon1", UAV_ID, 0.0, 20.0,
        inject=lambda r, t0: inj.shift_anchor(r, "beacon1", (3.0, 0.0, 0.0)),
    )  # fmt: skip
    run = run_case(case, sim.records, sim.truth, sim.scenario.t0_s, load_config())
    assert "checks.anchor_offset" in run.watch.first
    assert run.flagged["beacon1"] >= 1
    others = {n: k for n, k in run.flagged.items() if n != "beacon1"}
    assert not any(others.values())


@pytest.mark.integration  # a 60 s log: 8-20 s
def test_a_gps_jump_is_set_aside_and_a_node_back_elsewhere_is_reported() -> None:
    # seed 4: s4, where s1 comes back, is 33 m from it
    sim = simulate_trackio(TrackioScenario(seed=4, duration_s=60.0, n_hop1_static=4))
    t0 = sim.scenario.t0_s

    def both(records: list[Record], t0: float) -> list[Record]:
        jumped = inj.jump_fixes(records, UAV_ID, t0 + 20.0, t0 + 25.0, (20.0, 0.0, 0.0))
        return inj.relocate(jumped, "s1", STAND_IN, t0 + 15.0, t0 + 35.0)

    gps = Case("gps", UAV_ID, UAV_ID, 20.0, 30.0, inject=both)
    run = run_case(gps, sim.records, sim.truth, t0, load_config())
    assert "checks.fix_jump" in run.watch.first
    assert run.watch.first["checks.fix_jump"] - (t0 + 20.0) < 1.0
    assert run.status[UAV_ID].self_checks == 0  # the jump did not pull it off its ranges
    back = run.status["s1"].checks["reentry"]
    assert back["t"] >= t0 + 35.0 and back["moved_m"] > 3.0  # type: ignore[operator]
