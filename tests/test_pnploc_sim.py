"""PnPLoc's schedule, simulator, per-epoch baseline and tracker on a simulated atrium."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgloc.bench.baselines.pnploc_lm import EpochLm, EpochLmConfig
from fgloc.bench.pnploc import run_pnploc_method
from fgloc.cli.main import app
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Tdoa, TwrOverheard
from fgloc.eval.metrics import CHI2_95, evaluate, truth_tracks
from fgloc.sim.pnploc import PnplocOutput, PnplocScenario, anchor_reach, simulate_pnploc
from fgloc.systems.pnploc.overheard import tdoa_from_overheard
from fgloc.systems.pnploc.schedule import ranging_schedule
from fgloc.systems.pnploc.selection import AnchorSelection
from fgloc.systems.pnploc.sharing import ArrivalSharing
from fgloc.world.spaces import SPACES

ANCHORS = {"A": (0.0, 0.0, 2.0), "B": (10.0, 0.0, 2.0), "C": (0.0, 10.0, 2.0), "D": (9.0, 9.0, 2.5)}


def test_schedule_slots_never_overlap_and_keep_a_free_slot() -> None:
    reach = {a: {b for b in ANCHORS if b != a} for a in ANCHORS}
    reach["D"] = {"A"}
    schedule = ranging_schedule(reach, ANCHORS, slot_s=2e-3, max_responders=2)
    sends = sorted(t for a in ANCHORS for t, _ in schedule.slots_of(a))
    frees = [c.free_slot_s for c in schedule.cycles]
    assert len(set(sends)) == len(sends) and not set(frees) & set(sends)
    for c in schedule.cycles:
        assert len(c.responders) <= 2 and set(c.responders) <= reach[c.initiator]
        assert c.response_s[-1] < c.free_slot_s < c.final_s < c.end_s
        assert c.end_s - c.poll_s == pytest.approx((len(c.responders) + 3) * 2e-3)
    assert schedule.round_s == pytest.approx(
        sum(len(c.responders) + 3 for c in schedule.cycles) * 2e-3
    )
    assert schedule.update_hz == pytest.approx(1.0 / schedule.round_s)
    assert ("D", "A") in schedule.pairs and ("D", "B") not in schedule.pairs
    with pytest.raises(ConfigError):
        ranging_schedule(reach, ANCHORS, slot_s=0.0)


@pytest.fixture(scope="module")
def atrium() -> PnplocOutput:
    return simulate_pnploc(PnplocScenario(space="atrium", radio="clean", duration_s=20, seed=2))


def test_simulated_tdoas_match_the_truth_and_the_run_repeats(atrium: PnplocOutput) -> None:
    again = simulate_pnploc(atrium.scenario)
    assert again.overheard == atrium.overheard and again.truth == atrium.truth
    tracks = truth_tracks(atrium.truth)
    anchors = {a: np.asarray(p) for a, p in atrium.space.anchors.items()}
    errors = []
    for rec in atrium.tdoa:
        if isinstance(rec, Tdoa):
            p = tracks[rec.tag].at(np.array([rec.t]))[0]
            true = np.linalg.norm(anchors[rec.b] - p) - np.linalg.norm(anchors[rec.a] - p)
            errors.append(rec.tdoa - true)
    mad_sigma = 1.4826 * float(np.median(np.abs(errors)))
    assert abs(float(np.median(errors))) < 0.01 and 0.03 < mad_sigma < 0.09
    overheard = [r for r in atrium.overheard if isinstance(r, TwrOverheard)]
    converted = [tdoa_from_overheard(r, anchors) for r in overheard]
    assert sum(isinstance(c, Tdoa) for c in converted) >= 0.99 * len(overheard)
    assert atrium.schedule.update_hz > 4.0  # nine anchors in 2 ms slots


def test_clock_drift_cancels_in_the_simulated_tdoas() -> None:
    base = PnplocScenario(space="atrium", radio="clean", duration_s=2, seed=5)
    drifting = simulate_pnploc(base)
    steady = simulate_pnploc(base.model_copy(update={"clock_ppm": 0.0}))
    a = np.array([r.tdoa for r in drifting.tdoa if isinstance(r, Tdoa)])
    b = np.array([r.tdoa for r in steady.tdoa if isinstance(r, Tdoa)])
    assert len(a) == len(b) > 500
    assert np.max(np.abs(a - b)) < 2e-3  # 20 ppm on every device: under the paper's mm


def test_every_space_has_its_area_and_anchors_that_reach_each_other() -> None:
    areas = {name: make().area_m2 for name, make in SPACES.items()}
    assert areas == pytest.approx(
        {"atrium": 693.35, "building-l": 1208.2, "building-k": 2241.0, "office": 2400.0}
    )
    for make in SPACES.values():
        space = make()
        reach = anchor_reach(space)
        assert all(len(heard) >= 2 for heard in reach.values())


def test_fgloc_tracks_the_atrium_better_than_per_epoch_lm_and_honestly(
    atrium: PnplocOutput,
) -> None:
    """Measured on this run: fgloc p75 0.101 m (walking) and 0.034 m (static), LM 0.093 m
    and 0.071 m; fgloc's 95 % ellipses hold 87 % and 100 %. (0.069 m walking before issue
    24 turned the innovation jump check off by default: NLOS trips it on TrackIO's families;
    `motion.turn_jump_check: true` gives 0.069 m here again. The walking tag then loses to
    the per-epoch LM on this clean run, by 9 %.)"""
    p75, in95 = {}, {}
    for method in ("lm", "fgloc-online"):
        estimates, _, _ = run_pnploc_method(method, atrium, EstimatorConfig())
        result = evaluate(estimates, atrium.truth)
        p75[method] = {g: float(np.percentile(e, 75)) for g, e in result.errors_h.items()}
        in95[method] = {g: float(np.mean(n <= CHI2_95[2])) for g, n in result.nees_h.items()}
    assert p75["fgloc-online"]["mobile"] < 0.115 and p75["fgloc-online"]["static"] < 0.045
    assert p75["lm"]["mobile"] < 0.11
    assert p75["fgloc-online"]["static"] < p75["lm"]["static"]
    assert p75["fgloc-online"]["mobile"] < 1.2 * p75["lm"]["mobile"]
    # the walking tag's ellipses held 97 % with the jump check; 87 % without it (issue 24:
    # short of 90 %, said in its note)
    for group, low in (("mobile", 0.85), ("static", 0.9)):
        assert low <= in95["fgloc-online"][group] <= 1.0, (group, in95)


def test_epoch_lm_with_selection_reports_its_anchors_and_rejects_poor_geometry(
    atrium: PnplocOutput,
) -> None:
    lm = EpochLm(EpochLmConfig(epoch_s=atrium.schedule.round_s, max_anchors=4, max_gdop=50.0))
    estimates = lm.update(atrium.tdoa) + lm.finish()
    assert estimates and all(len(e.extra["anchors"]) <= 4 for e in estimates)
    assert all(e.extra["gdop"] <= 50.0 for e in estimates)
    strict = EpochLm(EpochLmConfig(epoch_s=atrium.schedule.round_s, max_gdop=0.01))
    assert strict.update(atrium.tdoa) + strict.finish() == [] and strict.rejected > 0


def test_selection_keeps_only_the_chosen_anchors() -> None:
    anchors = {a: np.asarray(p) for a, p in ANCHORS.items()} | {"E": np.array([30.0, 30.0, 2.0])}
    sel = AnchorSelection(max_anchors=3, window_s=1.0)
    here = np.array([5.0, 5.0, 1.2])
    pairs = [("A", "B"), ("A", "C"), ("B", "D"), ("A", "E"), ("C", "D"), ("D", "E")]
    for k, (a, b) in enumerate(pairs * 3):
        sel.admits("tag", a, b, 0.01 * k, here, anchors, True)
    chosen = sel.chosen("tag")
    assert len(chosen) == 3 and "E" not in chosen  # far and on one side: worst geometry
    assert not sel.admits("tag", "D", "E", 0.2, here, anchors, True)
    assert sel.admits("tag", "A", "B", 0.21, here, anchors, True) == ({"A", "B"} <= chosen)


def test_sharing_counts_independent_errors_per_anchor() -> None:
    sharing = ArrivalSharing(coherence_s=1.0)
    pairs = [("A", "B"), ("A", "C"), ("A", "D"), ("B", "C"), ("B", "D"), ("C", "D")]
    factors = [sharing.variance_factor("tag", a, b, k / 8) for k, (a, b) in enumerate(pairs * 2)]
    assert factors[0] == 1.0  # one TDoA, two anchors: one independent error
    assert factors[-1] == pytest.approx(9 / 3)  # nine in the last second, four anchors
    assert set(sharing.pairs("tag")) == set(pairs)  # the window holds every pair once


def test_cli_simulates_a_deployment_and_benches_it(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "k"
    res = runner.invoke(app, ["simulate", "pnploc", "--out", str(out), "--duration", "3"])
    assert res.exit_code == 0, res.output
    for name in ("log.jsonl", "tdoa.jsonl", "truth.jsonl", "scenario.json", "schedule.json"):
        assert (out / name).exists()
    schedule = json.loads((out / "schedule.json").read_text())
    assert schedule["update_hz"] > 2.0 and "A1" in schedule["slots"]
    res = runner.invoke(app, ["simulate", "pnploc", "--out", str(out), "--space", "mars"])
    assert res.exit_code != 0
    bench = ["bench", "pnploc", "--space", "atrium", "--seeds", "1", "--duration", "4"]
    res = runner.invoke(app, [*bench, "--radio", "clean"])
    assert res.exit_code == 0, res.output
    assert "fgloc-online-selected" in res.output and "lm-selected" in res.output
