"""The TrackIO testbed simulator keeps to the paper's layout and to the log format."""

from __future__ import annotations

import io

import numpy as np

from fgloc.logformat import ReadReport, iter_records, write_records
from fgloc.measurements import Altitude, Anchor, Fix, Range, record_time
from fgloc.sim.radio import RadioModel
from tests.helpers import simulated_testbed


def test_layout_and_groups_follow_the_simulated_testbed() -> None:
    sim = simulated_testbed()
    groups = sorted(n.group for n in sim.nodes)
    assert groups.count("hop1-static") == 3 and groups.count("hop1-walking") == 3
    assert groups.count("hop2-static") == 2 and groups.count("hop2-walking") == 1
    assert sum(isinstance(r, Anchor) for r in sim.records) == 4
    heights = sorted(a.xyz[2] for a in sim.records if isinstance(a, Anchor))
    assert heights[-1] - heights[0] > 2.0  # vertical diversity on the vehicle


def test_hop2_nodes_are_ranged_only_by_other_nodes() -> None:
    sim = simulated_testbed()
    hop2 = {n.id for n in sim.nodes if n.group.startswith("hop2")}
    uav_links = {r.b for r in sim.records if isinstance(r, Range) and r.a == "uav"}
    assert not hop2 & uav_links
    assert any(isinstance(r, Range) and r.a in hop2 for r in sim.records)


def test_rounds_at_six_hertz_and_gps_with_metres_of_error() -> None:
    sim = simulated_testbed()
    uav_times = sorted({r.t for r in sim.records if isinstance(r, Range) and r.a == "uav"})
    assert (
        np.median(np.diff(uav_times)) == np.float64(1 / 6)
        or abs(np.median(np.diff(uav_times)) - 1 / 6) < 1e-9
    )
    truth = {(t.id, round(t.t, 1)): np.array(t.xyz) for t in sim.truth}
    errors = [
        np.linalg.norm(np.array(f.xyz[:2]) - truth[("uav", round(f.t, 1))][:2])
        for f in sim.records
        if isinstance(f, Fix) and ("uav", round(f.t, 1)) in truth
    ]
    assert 0.8 < np.median(errors) < 4.0


def test_piggybacked_hop2_ranges_arrive_late_but_within_a_second() -> None:
    sim = simulated_testbed()
    newest, late = -np.inf, []
    for rec in sim.records:
        t = record_time(rec)
        if t is None:
            continue
        if t < newest:
            late.append(newest - t)
        newest = max(newest, t)
    assert late and max(late) < 1.0
    report = ReadReport()
    stream = io.StringIO()
    write_records(stream, sim.records)
    assert len(list(iter_records(io.StringIO(stream.getvalue()), report, strict=True))) == len(
        sim.records
    )


def test_packet_loss_grows_with_distance() -> None:
    radio = RadioModel()
    probs = [radio.success_prob(d, []) for d in (10.0, 30.0, 38.0, 41.0, 50.0)]
    assert probs == sorted(probs, reverse=True)
    assert probs[0] > 0.95 and probs[-1] == 0.0


def test_indoor_nodes_report_their_floor() -> None:
    sim = simulated_testbed()
    assert {a.id for a in sim.records if isinstance(a, Altitude)} == {n.id for n in sim.nodes[1:]}


def test_simulation_is_reproducible_from_its_seed() -> None:
    a, b = simulated_testbed(seed=5, duration_s=10.0), simulated_testbed(seed=5, duration_s=10.0)
    assert a.records == b.records
