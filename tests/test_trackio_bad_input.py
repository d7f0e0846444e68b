"""TrackIO's bad input (issue 10): none of these stops the tracker, and each is reported."""

from __future__ import annotations

from fgloc.core.config import load_config
from fgloc.core.records import Fix, Range, Record
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import RunSummary, run_online
from fgloc.systems.trackio.silence import Silence
from tests.helpers import simulated_testbed


def _run(records: list[Record]) -> RunSummary:
    return run_online(records, load_config(), ReadReport(), keep_estimates=True)


def test_a_uav_losing_gps_for_30_s_keeps_tracking_on_its_beacons_and_says_so() -> None:
    sim = simulated_testbed(seed=2, duration_s=70.0)
    t0 = sim.scenario.t0_s
    cut = [r for r in sim.records if not (isinstance(r, Fix) and t0 + 20 <= r.t < t0 + 50)]
    summary = _run(cut)
    gaps = [w for w in summary.warnings if w.startswith("no fix from 'uav' from t=")]
    assert len(gaps) == 1 and "(30.2 s)" in gaps[0]  # from the last fix before it, at 5 Hz
    states = {s.node_id: s.state for s in summary.status}
    assert states["uav"] == "tracking"
    during = [e for e in summary.estimates if t0 + 25 <= e.t < t0 + 50]
    by_group = evaluate(during, sim.truth).by_group()
    # the four beacons hold the UAV: at a2d5962 0.46 m during the gap, hop1-static 0.58 m
    assert by_group["uav"].h_median < 0.6
    assert by_group["hop1-static"].h_median < 0.9


def test_a_beacon_that_goes_silent_is_reported_and_the_others_carry_on() -> None:
    sim = simulated_testbed(seed=2, duration_s=40.0)
    t0 = sim.scenario.t0_s

    def silent(r: Record) -> bool:
        return isinstance(r, Range) and "beacon2" in (r.a, r.b) and r.t >= t0 + 10.0

    summary = _run([r for r in sim.records if not silent(r)])
    assert any("no range to anchor from 'beacon2' since t=" in w for w in summary.warnings)
    late = [e for e in summary.estimates if e.t >= t0 + 20]
    assert evaluate(late, sim.truth).by_group()["uav"].h_median < 0.6  # 0.54 m at a2d5962


def test_a_node_whose_uav_link_drops_out_every_other_second_keeps_its_hop() -> None:
    """s1 unheard by the UAV every other second (hop2 then, through the other nodes, by the
    window alone); its link's delivery rate says a second of silence is one a link in reach
    keeps, so s1 stays hop1 (before: over 20 changes)."""
    sim = simulated_testbed(seed=2, duration_s=40.0)
    t0 = sim.scenario.t0_s

    def flap(r: Record) -> bool:
        unheard = int(r.t - t0) % 2 == 1 if isinstance(r, Range) else False
        return isinstance(r, Range) and r.a == "uav" and r.b == "s1" and unheard

    summary = _run([r for r in sim.records if not flap(r)])
    s1 = next(s for s in summary.status if s.node_id == "s1")
    assert s1.state == "tracking" and s1.hop_changes <= 2
    mine = [e for e in summary.estimates if e.id == "s1" and e.t >= t0 + 10]
    assert {e.extra.get("hop") for e in mine} >= {1}
    assert evaluate(mine, sim.truth).by_group()["hop1-static"].h_median < 1.0


def test_silences_are_reported_when_they_end_and_while_they_last() -> None:
    quiet = Silence("fix", gap_s=5.0)
    for t in (0.0, 1.0, 9.0, 10.0):
        quiet.heard("uav", t)
    quiet.heard("uav2", 0.0)
    quiet.seen(10.0)
    assert quiet.messages() == [
        "no fix from 'uav' from t=1.0 to 9.0 s (8.0 s)",
        "no fix from 'uav2' since t=0.0 s (10.0 s)",
    ]
