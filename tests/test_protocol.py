"""TrackIO's concurrent ranging model (§3.3): order, no collisions, timeouts, piggyback delay,
scaling, the sequential baseline, bad input, and `fgloc bench protocol`."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fgloc.bench.protocol import bench_topology, format_protocol, protocol_bench
from fgloc.cli.main import app
from fgloc.core.errors import ConfigError
from fgloc.systems.trackio.protocol import (
    PAIR_FINAL_AIRTIME_S,
    POLL_AIRTIME_S,
    RESP_AIRTIME_S,
    RESP_SLOT_S,
    RESP_TIMEOUT_S,
    TURNAROUND_S,
    TWR_EXCHANGE_S,
    UAV,
    Topology,
    concurrent_round,
    sequential_round,
)

PAPER = Topology(
    hop1=(2, 4, 6, 8, 10, 12),
    hop2={13: frozenset({2, 4, 6}), 7: frozenset({6, 8, 10}), 9: frozenset({10, 12})},
    beacons=(1, 3, 5, 11),
)


def hears(t: Topology, a: int, b: int) -> bool:
    """Whether a and b are within hearing of each other in t."""
    pairs = {(UAV, n) for n in (*t.hop1, *t.beacons)}
    pairs |= {(n, h) for n, hs in (*t.hop2.items(), *t.hop3.items()) for h in hs}
    return a == b or (a, b) in pairs or (b, a) in pairs


def test_the_exchange_constants_sum_to_the_papers_16_7_ms() -> None:
    total = POLL_AIRTIME_S + RESP_AIRTIME_S + PAIR_FINAL_AIRTIME_S + 3 * TURNAROUND_S
    assert total == pytest.approx(TWR_EXCHANGE_S)
    assert TURNAROUND_S > 0


def test_event_order_poll_resps_by_id_final_dist_ests_then_hop2_blocks() -> None:
    s = concurrent_round(PAPER)
    kinds = [(e.sender, e.kind) for e in s.events]
    responders = sorted([*PAPER.hop1, *PAPER.beacons])
    uav = (
        [(UAV, "POLL")]
        + [(r, "RESP") for r in responders]
        + [(UAV, "FINAL")]
        + [(r, "DIST_EST") for r in responders]
    )
    assert kinds[: len(uav)] == uav
    rest = kinds[len(uav) :]
    expected = []
    for n in sorted(PAPER.hop2):  # bitmap order
        expected += [(n, "POLL"), *((h, "RESP") for h in sorted(PAPER.hop2[n])), (n, "FINAL")]
    assert rest == expected
    blocks = [e.block for e in s.events[len(uav) :]]
    assert blocks == [n for n in sorted(PAPER.hop2) for _ in range(len(PAPER.hop2[n]) + 2)]
    starts = [e.t_start_s for e in s.events]
    assert starts == sorted(starts)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 40), share=st.floats(0.0, 0.6), heard=st.integers(1, 4))
def test_no_two_transmissions_overlap_within_hearing(n: int, share: float, heard: int) -> None:
    t = bench_topology(n, hop2_share=share, hop2_hears=heard)
    for schedule in (concurrent_round(t), sequential_round(t)):
        tx = schedule.transmissions()
        for i, a in enumerate(tx):
            for b in tx[i + 1 :]:
                if b.t_start_s >= a.t_end_s:
                    continue
                assert not hears(t, a.sender, b.sender), (a, b)
                assert not (a.receivers | {a.sender}) & (b.receivers | {b.sender}), (a, b)


def test_a_lost_resp_costs_exactly_one_timeout_slot() -> None:
    full = concurrent_round(PAPER)
    lost = concurrent_round(PAPER, lost=[(UAV, 4)])
    timeouts = [e for e in lost.events if e.kind == "TIMEOUT"]
    assert len(timeouts) == 1
    assert timeouts[0].t_end_s - timeouts[0].t_start_s == pytest.approx(RESP_TIMEOUT_S)

    def final_start(s: object) -> float:
        return next(e.t_start_s for e in s.events if e.kind == "FINAL" and e.sender == UAV)  # type: ignore[attr-defined]

    # the RESP phase is one RESP slot shorter and one timeout slot longer
    assert final_start(lost) - final_start(full) == pytest.approx(RESP_TIMEOUT_S - RESP_SLOT_S)
    # node 4 is out of the bitmap: no range to the UAV, no DIST_EST
    assert not any(e.sender == 4 and e.kind == "DIST_EST" for e in lost.events)
    assert (UAV, 4) not in {(r.a, r.b) for r in lost.ranges}
    # a lost RESP inside a hop2 block times out the same way
    hop2_lost = concurrent_round(PAPER, lost=[(7, 8)])
    timeout = next(e for e in hop2_lost.events if e.kind == "TIMEOUT")
    assert timeout.sender == 7 and timeout.block == 7
    assert (7, 8) not in {(r.a, r.b) for r in hop2_lost.ranges}


def test_hop1_hop2_ranges_arrive_one_round_after_they_are_measured() -> None:
    s = concurrent_round(PAPER)
    assert len(s.ranges) == 10 + sum(len(h) for h in PAPER.hop2.values())
    dist_est_end = {e.sender: e.t_end_s for e in s.events if e.kind == "DIST_EST"}
    for r in s.ranges:
        if r.a == UAV:
            assert r.arrives_s == dist_est_end[r.b] < s.latency_s
            assert r.measured_s < r.arrives_s
        else:  # measured in this round's hop2 block, carried on next round's DIST_EST
            assert r.arrives_s == pytest.approx(dist_est_end[r.b] + s.latency_s)
            assert r.measured_s > dist_est_end[r.b]


def test_hop2_hop3_ranges_arrive_two_rounds_late() -> None:
    t = Topology(hop1=(1, 2), hop2={3: frozenset({1, 2})}, hop3={4: frozenset({3})})
    s = concurrent_round(t)
    r = next(r for r in s.ranges if r.a == 4)
    dist_est_end = {e.sender: e.t_end_s for e in s.events if e.kind == "DIST_EST"}
    assert r.arrives_s == pytest.approx(dist_est_end[1] + 2 * s.latency_s)
    assert [e.sender for e in s.events][-3:] == [4, 3, 4]  # hop3 block last


def test_latency_grows_linearly_with_hop1_count() -> None:
    lat = [concurrent_round(Topology(hop1=tuple(range(1, k + 1)))).latency_s for k in range(1, 9)]
    steps = [b - a for a, b in itertools.pairwise(lat)]
    # each hop1 node adds a RESP and a DIST_EST slot, and 4 bytes to the FINAL
    assert max(steps) - min(steps) < 0.05e-3
    assert steps[0] > 2 * RESP_SLOT_S * 0.9


@pytest.mark.parametrize("n", [2, 3, 5, 9, 20, 50])
@pytest.mark.parametrize("beacons", [0, 4])
def test_sequential_is_slower_than_concurrent(n: int, beacons: int) -> None:
    t = bench_topology(n, beacons=beacons)
    assert sequential_round(t).latency_s > concurrent_round(t).latency_s


def test_sequential_is_one_exchange_and_report_per_pair() -> None:
    s = sequential_round(PAPER)
    pairs = 10 + sum(len(h) for h in PAPER.hop2.values())
    assert [e.kind for e in s.events].count("POLL") == pairs
    assert len(s.ranges) == pairs
    assert all(r.arrives_s <= s.latency_s for r in s.ranges)


def test_bad_input_is_a_typed_error_or_reported() -> None:
    with pytest.raises(ConfigError, match="twice"):
        concurrent_round(Topology(hop1=(1, 2), beacons=(2,)))
    with pytest.raises(ConfigError, match="not in the topology"):
        concurrent_round(Topology(hop1=(1,), hop2={2: frozenset({9})}))
    with pytest.raises(ConfigError, match="not a hop1"):
        sequential_round(Topology(hop1=(1,), hop2={2: frozenset({1}), 3: frozenset({2})}))
    with pytest.raises(ConfigError, match="IDs are integers"):
        concurrent_round(Topology(hop1=(0,)))
    with pytest.raises(ConfigError, match="lost"):
        concurrent_round(PAPER, lost=[(UAV, 99)])
    s = concurrent_round(Topology(hop1=(1,), hop2={2: frozenset(), 3: frozenset({1})}))
    assert s.skipped and "2" in s.skipped[0]
    assert not any(e.sender == 2 for e in s.events)
    assert any(e.sender == 3 for e in s.events)


def test_bench_rows_and_cli() -> None:
    rows = protocol_bench([5, 9])
    assert [(r.hop1, r.hop2, r.beacons) for r in rows] == [(4, 1, 4), (6, 3, 4)]
    assert all(r.speedup > 1 for r in rows)
    assert "speed-up" in format_protocol(rows)
    result = CliRunner().invoke(app, ["bench", "protocol", "--sizes", "5,9", "--simulated", "0"])
    assert result.exit_code == 0, result.output
    assert result.output.count("\n") == 3
    sim = CliRunner().invoke(app, ["bench", "protocol", "--sizes", "5", "--simulated", "1"])
    assert sim.exit_code == 0 and "seed 1:" in sim.output and "Hz" in sim.output
    bad = CliRunner().invoke(app, ["bench", "protocol", "--sizes", "five"])
    assert bad.exit_code != 0
