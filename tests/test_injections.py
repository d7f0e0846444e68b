"""The faults `fgloc bench badinput` injects (`fgloc.bench.injections`): each changes what it
says and nothing else, and leaves its input as it was."""

from __future__ import annotations

from fgloc.bench.injections import jump_fixes, link_excess, relocate, shift_anchor
from fgloc.core.records import Altitude, Anchor, Fix, Range, Record, Truth

LOG: list[Record] = [
    Anchor("beacon1", (1.0, 2.0, 3.0), 0.03),
    Anchor("beacon2", (4.0, 5.0, 6.0), 0.03),
    Fix(9.0, "uav", (0.0, 0.0, 8.0), 2.5),
    Fix(10.0, "uav", (1.0, 0.0, 8.0), 2.5),
    Fix(15.0, "uav", (2.0, 0.0, 8.0), 2.5),
    Range(10.0, "uav", "s2", 12.0, 0.1),
    Range(11.0, "s2", "uav", 12.5, 0.1),
    Range(11.0, "uav", "s1", 9.0, 0.1),
    Range(20.0, "uav", "s2", 13.0, 0.1),
    Altitude(5.0, "s1", 7.6, 0.3),
    Range(5.0, "s1", "s4", 3.0, 0.1),
    Range(6.0, "uav", "s4", 8.0, 0.1),
    Range(12.0, "uav", "s1", 9.5, 0.1),
    Range(25.0, "uav", "s4", 8.5, 0.1),
    Range(25.0, "s4", "d1", 20.0, 0.1),
    Altitude(26.0, "s4", 7.6, 0.3),
    Range(26.0, "s1", "s4", 3.0, 0.1),
]


def _names(r: Record) -> tuple[str, ...]:
    return (r.a, r.b) if isinstance(r, Range) else (str(getattr(r, "id", "")),)


def test_an_anchor_moved_and_only_it() -> None:
    out = shift_anchor(LOG, "beacon1", (3.0, 0.0, -1.0))
    assert out[0] == Anchor("beacon1", (4.0, 2.0, 2.0), 0.03)
    assert out[1:] == LOG[1:]
    assert LOG[0] == Anchor("beacon1", (1.0, 2.0, 3.0), 0.03)  # its input as it was


def test_fixes_jump_within_the_span_only() -> None:
    out = jump_fixes(LOG, "uav", 10.0, 15.0, (20.0, 0.0, 0.0))
    assert [r.xyz[0] for r in out if isinstance(r, Fix)] == [0.0, 21.0, 2.0]
    assert jump_fixes(LOG, "w1", 0.0, 99.0, (20.0, 0.0, 0.0)) == LOG


def test_a_link_is_longer_both_ways_round_within_the_span() -> None:
    out = link_excess(LOG, "s2", "uav", 10.0, 20.0, 1.5)
    ranges = [(r.t, r.range) for r in out if isinstance(r, Range) and {r.a, r.b} == {"uav", "s2"}]
    assert ranges == [(10.0, 13.5), (11.0, 14.0), (20.0, 13.0)]
    others = [r for r in out if not (isinstance(r, Range) and {r.a, r.b} == {"uav", "s2"})]
    assert others == [r for r in LOG if r not in LOG[5:7] and r is not LOG[8]]


def test_a_node_relocated_is_silent_then_has_the_stand_ins_records() -> None:
    out = relocate(LOG, "s1", "s4", 11.0, 25.0)
    assert "s4" not in {n for r in out for n in _names(r)}
    s1 = [r for r in out if "s1" in _names(r)]
    # before the silence its own (one with the stand-in went: the stand-in is not in the
    # log), none during it, the stand-in's from its end (one between the two, dropped)
    assert s1 == [
        Altitude(5.0, "s1", 7.6, 0.3),
        Range(25.0, "uav", "s1", 8.5, 0.1),
        Range(25.0, "s1", "d1", 20.0, 0.1),
        Altitude(26.0, "s1", 7.6, 0.3),
    ]
    assert Range(11.0, "uav", "s1", 9.0, 0.1) not in out  # at the silence's start: gone
    assert LOG[0] in out and Fix(9.0, "uav", (0.0, 0.0, 8.0), 2.5) in out


def test_truth_is_relocated_alike() -> None:
    truth = [Truth(t, n, (float(t), 0.0, 0.0)) for t in (1.0, 30.0) for n in ("s1", "s4")]
    out = relocate(truth, "s1", "s4", 10.0, 20.0)
    assert out == [Truth(1.0, "s1", (1.0, 0.0, 0.0)), Truth(30.0, "s1", (30.0, 0.0, 0.0))]
