"""The simulator's rounds as TrackIO's concurrent protocol runs them, hop3 nodes, several
UAVs, and the hops the pipeline writes against the simulator's own."""

from __future__ import annotations

import json

import numpy as np

from fgloc.bench.multihop import _hop_agreement
from fgloc.core.config import load_config
from fgloc.core.records import Fix, Range
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import run_online
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.systems.trackio.protocol import TWR_EXCHANGE_S


def _sim(**options: object):  # type: ignore[no-untyped-def]
    return simulate_trackio(
        TrackioScenario.model_validate({"seed": 2, "duration_s": 20.0} | options)
    )


def test_protocol_rounds_last_as_long_as_their_schedule_and_follow_it() -> None:
    sim = _sim()
    starts = np.array([t for t, _ in sim.hops["uav"]])
    latency = np.array(sim.round_latencies_s)
    np.testing.assert_allclose(np.diff(starts), np.maximum(latency[:-1], 1 / 6), atol=1e-9)
    # the testbed's round: about twelve exchanges' worth of airtime, far below sequential
    assert 10 * TWR_EXCHANGE_S < np.median(latency) < 20 * TWR_EXCHANGE_S
    uav_ranges = [r for r in sim.records if isinstance(r, Range) and r.a == "uav"]
    first = [r for r in uav_ranges if starts[0] <= r.t < starts[1]]
    assert len({r.t for r in first}) == 1  # one FINAL closes every range of the UAV's block
    hop1 = {r.b for r in first if not r.b.startswith("beacon")}
    assert hop1 == {n for n, h in sim.hops["uav"][0][1].items() if h == 1}


def test_scenario_json_says_the_rate_the_rounds_ran_at_and_the_nominal_one() -> None:
    """It said round_hz 6.0 of rounds that ran at 4.4 a second."""
    for ranging, uavs in (("protocol", 2), ("fixed", 1)):
        sim = simulate_trackio(TrackioScenario(seed=2, duration_s=4.0, ranging=ranging, uavs=uavs))
        said = json.loads(sim.scenario_json())
        assert "round_hz" not in said and said["round_hz_nominal"] == 6.0
        per_uav = [len(r) / 4.0 for r in sim.hops.values()] or [sim.stats["rounds"] / 4.0]
        assert said["round_hz_achieved"] == round(float(np.mean(per_uav)), 3)
        assert (said["round_hz_achieved"] < 5.0) == (ranging == "protocol")
        assert set(said) - {"round_hz_nominal", "round_hz_achieved"} == set(
            sim.scenario.model_dump()
        ) - {"round_hz"}


def test_hop2_ranges_ride_on_the_next_round_and_arrive_in_order() -> None:
    sim = _sim()
    ranges = [r for r in sim.records if isinstance(r, Range)]
    starts = [t for t, _ in sim.hops["uav"]]
    hops0 = sim.hops["uav"][0][1]
    hop2_first = [r for r in ranges if hops0.get(r.a) == 2 and starts[0] <= r.t < starts[1]]
    assert hop2_first
    # measured in round 0, they reach the station after round 1's UAV ranges
    position = {id(r): i for i, r in enumerate(sim.records)}
    round1_uav = [r for r in ranges if r.a == "uav" and starts[1] <= r.t < starts[2]]
    assert min(position[id(r)] for r in hop2_first) > min(position[id(r)] for r in round1_uav)


def test_annex_nodes_are_hop3_and_are_tracked_through_hop2_nodes() -> None:
    sim = _sim(n_hop3_static=2, duration_s=30.0)
    hop3 = [n.id for n in sim.nodes if n.group == "hop3-static"]
    true = [rounds[1].get(n) for rounds in sim.hops["uav"] for n in hop3]
    assert true.count(3) > 0.5 * len(true)  # mostly heard through hop2 nodes only
    peers = {r.b for r in sim.records if isinstance(r, Range) and r.a in hop3}
    assert peers and all(p.startswith(("d", "m")) for p in peers)  # hop2 nodes only
    summary = run_online(list(sim.records), load_config(), ReadReport(), keep_estimates=True)
    # a coasting estimate (not heard this round) has no hop; links of consecutive rounds in
    # one window may chain a node one hop further than any single round does
    written = [e.extra["hop"] for e in summary.estimates if e.id in hop3 and "hop" in e.extra]
    assert written and set(written) <= {2, 3, 4} and written.count(3) > 0.5 * len(written)
    right, total = _hop_agreement(summary.estimates, sim.hops)
    assert total > 0 and right / total > 0.8  # measured 0.91 on this seed
    states = {s.node_id: s for s in summary.status}
    assert all(states[n].state == "tracking" for n in hop3)


def test_two_uavs_each_with_its_beacons_and_gps_range_the_same_nodes() -> None:
    sim = _sim(uavs=2)
    uavs = sorted(n.id for n in sim.nodes if n.group == "uav")
    assert uavs == ["uav", "uav-east"]
    fixes = {r.id for r in sim.records if isinstance(r, Fix)}
    assert fixes == set(uavs)
    ranged = {u: {r.b for r in sim.records if isinstance(r, Range) and r.a == u} for u in uavs}
    assert {f"beacon{i}" for i in range(1, 5)} <= ranged["uav"]
    assert {f"beacon{i}" for i in range(5, 9)} <= ranged["uav-east"]
    assert ranged["uav"] & ranged["uav-east"] - {f"beacon{i}" for i in range(1, 9)}


def test_simulate_trackio_takes_the_new_options_and_refuses_bad_ones(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    run = CliRunner().invoke
    ok = run(
        app,
        [
            "simulate",
            "trackio",
            "--out",
            str(tmp_path / "a"),
            "--duration",
            "5",
            "--uavs",
            "2",
            "--hop3-static",
            "1",
            "--ranging",
            "fixed",
        ],
    )
    assert ok.exit_code == 0, ok.output
    bad = run(app, ["simulate", "trackio", "--out", str(tmp_path / "b"), "--uavs", "9"])
    from fgloc.core.errors import ConfigError

    assert isinstance(bad.exception, ConfigError) and "uavs" in str(bad.exception)
    assert bad.exception.exit_code == 2
