"""TrackIO hops (fgloc.systems.trackio.hops): who heard whom, each round."""

from __future__ import annotations

import json
from pathlib import Path

from fgloc.core.records import Anchor, Estimate, Fix, Range
from fgloc.systems.trackio.hops import HopEstimator, RoundHops, hops_offline


def _ranges(t: float, pairs: list[tuple[str, str]]) -> list[Range]:
    return [Range(t, a, b, 5.0, 0.1) for a, b in pairs]


def test_hops_follow_the_links_from_the_uav_and_beacons_pass_nothing_on() -> None:
    hops = RoundHops()
    records = [Anchor("bc", (0.0, 0.0, 1.0)), Fix(1.0, "uav", (0.0, 0.0, 8.0), 1.0)]
    pairs = [("uav", "bc"), ("uav", "a"), ("a", "b"), ("b", "c"), ("bc", "z")]
    found = hops.update(records + _ranges(1.0, pairs), 1.0)
    assert found == {"a": 1, "b": 2, "c": 3}  # z hears only a beacon: no hop
    out = hops.annotate([Estimate(1.0, "c", (0.0, 0.0, 0.0)), Estimate(1.0, "uav", (0, 0, 8))])
    assert [e.extra.get("hop") for e in out] == [3, 0]


def test_a_node_heard_directly_is_hop1_even_when_also_heard_through_others() -> None:
    est = HopEstimator()
    for a, b in [("uav", "a"), ("a", "b"), ("uav", "b")]:
        est.heard(1.0, a, b)
    assert est.update(1.0, {"uav"}, set()) == {"a": 1, "b": 1}


def test_a_link_heard_one_round_in_two_is_kept_and_a_silent_one_dropped() -> None:
    # one round at a time, the window shorter than two rounds
    est = HopEstimator(window_s=0.1)
    seen = []
    for k in range(30):
        t = k / 6
        est.heard(t, "uav", "a")
        est.heard(t, "a", "b")
        if k % 2 == 0 and k < 20:
            est.heard(t, "uav", "b")  # at the edge of reach, then out of it
        seen.append(est.update(t, {"uav"}, set())["b"])
    assert seen[:20] == [1] * 20  # before: 1, 2, 1, 2, ... (19 changes)
    # b's link was heard half the time: gone once silence that long is below 1 %
    # ((1 - p)^s < 0.01 with p about 0.5: seven rounds after its last range at round 18)
    assert seen[-1] == 2 and 1 not in seen[27:]
    assert est.changes["b"] == 1 and est.changes["a"] == 0


def test_a_link_heard_every_round_is_dropped_after_a_round_or_two_of_silence() -> None:
    est = HopEstimator(window_s=0.1)
    seen = []
    for k in range(40):
        t = k / 6
        est.heard(t, "uav", "a")
        est.heard(t, "a", "b")
        if k < 30:
            est.heard(t, "uav", "b")
        seen.append(est.update(t, {"uav"}, set())["b"])
    assert seen[:30] == [1] * 30
    assert seen[33:] == [2] * 7  # rate near 0.95: gone within three silent rounds


def test_offline_hops_demote_a_node_whose_uav_link_stops() -> None:
    records: list = [Fix(0.0, "uav", (0.0, 0.0, 8.0), 1.0)]  # type: ignore[type-arg]
    for k in range(40):
        t = k / 6
        records += _ranges(t, [("uav", "a"), ("a", "b")] + ([("uav", "b")] if k < 10 else []))
    ests = [Estimate(k / 6 + 0.01, "b", (0, 0, 0)) for k in range(40)]
    _, out = hops_offline(records, ests, window_s=0.5, round_s=1 / 6)
    hops = [e.extra["hop"] for e in out]
    assert hops[:10] == [1] * 10 and hops[-20:] == [2] * 20


def test_offline_hops_annotate_each_estimate_at_its_round(tmp_path: Path) -> None:
    records = [Fix(0.0, "uav", (0.0, 0.0, 8.0), 1.0)]
    records += _ranges(0.05, [("uav", "a"), ("a", "b")])
    records += _ranges(2.05, [("uav", "b")])
    ests = [Estimate(0.1, "b", (0, 0, 0)), Estimate(2.1, "b", (0, 0, 0))]
    hops, out = hops_offline(records, ests, window_s=0.5, round_s=1 / 6)
    assert [e.extra["hop"] for e in out] == [2, 1]
    assert hops.estimator.changes["b"] == 1
    json.dumps([e.extra for e in out])  # plain JSON values
