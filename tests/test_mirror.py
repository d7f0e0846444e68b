"""The mirror ambiguity of a straight flight line: the `region` record (round trip, bad lines),
its geometry (inside / outside, the probability of a fit being where it allows), and the
entry of a node resolved by a region, by the sequential test as the other ends' path bends,
or kept ambiguous on a straight line; a region the ranges contradict is reported."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.core.config import load_config
from fgloc.core.errors import LogFormatError
from fgloc.core.records import Record, Region
from fgloc.estimator.initialize import Aperture, solve_lv
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.io.logformat import ReadReport, iter_records, parse_record, record_to_json, write_records
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import TrackioScenario, building_region, simulate_trackio
from fgloc.systems.trackio.mirror import (
    GEOMETRY_CHI2,
    WALD_BOUND,
    MirrorResolver,
    off_line_sigmas2,
    principal_line,
    reflected,
    symmetric,
)
from fgloc.systems.trackio.region import RegionPrism, signed_distance

BUILDING = ((0.0, 0.0), (50.0, 0.0), (50.0, 50.0), (0.0, 50.0))

# -- the record ------------------------------------------------------------------------------


def test_region_round_trips_in_memory() -> None:
    records = [
        Region(BUILDING, True, "building", 6.0, 9.5, ("s1", "w1")),
        Region(((0.0, -10.0), (60.0, -10.0), (60.0, -60.0), (0.0, -60.0)), False),
        Region(BUILDING, True, None, None, None, None, {"source": "floor plan"}),
    ]
    stream = io.StringIO()
    write_records(stream, records)
    report = ReadReport()
    back = list(iter_records(io.StringIO(stream.getvalue()), report, strict=True))
    assert back == records and report.bad == 0
    assert back[2].extra == {"source": "floor plan"}
    first = json.loads(stream.getvalue().splitlines()[0])
    assert first == {
        "type": "region",
        "polygon": [[0.0, 0.0], [50.0, 0.0], [50.0, 50.0], [0.0, 50.0]],
        "inside": True,
        "id": "building",
        "z_min": 6.0,
        "z_max": 9.5,
        "applies_to": ["s1", "w1"],
    }


def test_applies_to_all_is_the_same_as_absent() -> None:
    record = parse_record(
        {"type": "region", "polygon": BUILDING, "inside": True, "applies_to": "all"}
    )
    assert isinstance(record, Region) and record.applies_to is None
    assert "applies_to" not in record_to_json(record)


SQUARE = "[[0, 0], [10, 0], [10, 10], [0, 10]]"
BAD_REGIONS = [
    ('{"type": "region", "inside": true}', "missing field 'polygon'"),
    ('{"type": "region", "polygon": ' + SQUARE + "}", "missing field 'inside'"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": 1}', "true or false"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0]], "inside": true}', "3 to 256"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0], [2, 0]], "inside": true}', "no area"),
    ('{"type": "region", "polygon": [[0, 0], [4, 0], [0, 3], [3, 3]], "inside": true}',
     "self-intersecting"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0, 2], [0, 1]], "inside": true}', "[x, y]"),
    ('{"type": "region", "polygon": [[0, 0], [1e9, 0], [0, 1]], "inside": true}', "beyond"),
    ('{"type": "region", "polygon": [[0, 0], ["a", 0], [0, 1]], "inside": true}', "number"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "z_min": 5, "z_max": 2}',
     "above 'z_max'"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "applies_to": []}',
     "non-empty list"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "applies_to": ["a", ""]}',
     "non-empty string"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "id": 3}', "non-empty string"),
]  # fmt: skip


@pytest.mark.parametrize("line,reason", BAD_REGIONS)
def test_a_bad_region_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "region", "polygon": ' + SQUARE + ', "inside": true}'
    report = ReadReport()
    records = list(iter_records([good, line, good], report))
    assert len(records) == 2
    assert report.bad == 1 and report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason
    with pytest.raises(LogFormatError) as err:
        list(iter_records([good, line], ReadReport(), strict=True))
    assert err.value.line_no == 2 and reason in err.value.reason


# -- geometry --------------------------------------------------------------------------------


def test_signed_distance_and_inward_normal_either_winding() -> None:
    for polygon in (BUILDING, BUILDING[::-1]):
        prism = RegionPrism.of(Region(polygon, True), 0)
        d, n = signed_distance(prism.world_xy, np.array([20.0, 4.0]))
        assert d == pytest.approx(4.0) and n == pytest.approx([0.0, 1.0])
        d, n = signed_distance(prism.world_xy, np.array([20.0, -30.0]))
        assert d == pytest.approx(-30.0) and n == pytest.approx([0.0, 1.0])


def test_probability_in_the_region_along_the_nearest_wall() -> None:
    inside = RegionPrism.of(Region(BUILDING, True, "b", 6.0, 9.5), 0)
    outside = RegionPrism.of(Region(BUILDING, False), 0)
    cov = np.diag([4.0, 1.0, 0.0])  # sigma 1 m across the face y = 0
    near_face = np.array([20.0, 1.0, 7.6])
    assert inside.p_allowed(near_face, cov) == pytest.approx(norm.cdf(1.0))
    assert outside.p_allowed(near_face, cov) == pytest.approx(1.0 - norm.cdf(1.0))
    mirror = np.array([20.0, -21.0, 7.6])
    assert inside.p_allowed(mirror, cov) < 1e-12
    assert inside.p_allowed(np.array([20.0, 20.0, 12.0]), cov) < 1e-12  # above z_max
    assert inside.contains(near_face) and not inside.contains(mirror)


# -- the mirror at entry ---------------------------------------------------------------------

RANGE_SIGMA_M = 0.1
NODE = np.array([20.0, 8.0, 7.6])


def _aperture(path: str, t0: float = 0.0, seed: int = 0) -> Aperture:
    """3 s of 6 Hz ranges from a UAV at 5 m/s along y = -10 (straight, or bending 5 m)."""
    t = t0 + np.arange(0.0, 3.0, 1.0 / 6.0)
    x = 10.0 + 5.0 * (t % 6.0)
    y = -10.0 + (5.0 * np.sin(2 * np.pi * x / 30.0) if path == "wavy" else 0.0 * x)
    world_c = np.column_stack([x, y, np.full_like(x, 8.0)])
    rng = np.random.default_rng(seed)
    r = np.linalg.norm(world_c - NODE, axis=1) + rng.normal(0.0, RANGE_SIGMA_M, len(t))
    return Aperture(t, world_c, r, np.full(len(t), RANGE_SIGMA_M))


def _resolve(resolver: MirrorResolver, ap: Aperture, now: float, guess: np.ndarray | None = None):  # type: ignore[no-untyped-def]
    sol = solve_lv(ap, float(ap.t_s.mean()), z_fixed=7.6, static=True, guess_p=guess)
    assert sol is not None

    def refit(p: np.ndarray, v: np.ndarray):  # type: ignore[no-untyped-def]
        return solve_lv(ap, sol.t_ref, z_fixed=7.6, static=True, guess_p=p, multi_start=False)

    return sol, resolver.resolve("n1", sol, ap, np.zeros(len(ap)), refit, now)


def test_straight_line_keeps_both_mirrors_without_a_region() -> None:
    ap = _aperture("straight")
    assert off_line_sigmas2(ap, np.full(len(ap), 0.5), np.ones(len(ap), bool)) < 1e-6
    resolver = MirrorResolver()
    _, decision = _resolve(resolver, ap, 3.0)
    assert decision.chosen is None
    assert "two mirror hypotheses kept" in decision.reason
    assert decision.report is not None and decision.report["llr"] == 0.0
    ys = sorted(h["xyz"][1] for h in decision.report["hypotheses"])  # type: ignore[index,union-attr]
    assert ys == pytest.approx([-28.0, 8.0], abs=0.3)  # the node and its mirror through y = -10


def test_a_waiting_node_says_what_resolves_the_mirror() -> None:
    _, decision = _resolve(MirrorResolver(), _aperture("straight"), 3.0)
    assert "the flight path is a straight line here" in decision.reason
    assert "a `region` record in the log that allows one side only" in decision.reason
    assert "a flight path that turns off the line" in decision.reason
    everywhere = Region(((-100.0, -100.0), (100.0, -100.0), (100.0, 100.0), (-100.0, 100.0)), True)
    resolver = MirrorResolver()
    resolver.add_region(everywhere)
    _, decision = _resolve(resolver, _aperture("straight"), 3.0)
    assert decision.chosen is None and "the region 'region 1' allows both" in decision.reason


def test_a_region_picks_the_side_of_the_building() -> None:
    resolver = MirrorResolver()
    resolver.add_region(Region(BUILDING, True, "building"))
    ap = _aperture("straight")
    mirror_guess = np.array([20.0, -28.0, 7.6])
    _, decision = _resolve(resolver, ap, 3.0, guess=mirror_guess)
    assert decision.chosen is not None and decision.contradiction is None
    assert decision.chosen.world_p == pytest.approx(NODE, abs=0.3)
    assert not decision.chosen.ambiguous
    report = decision.report
    assert report is not None and report["decided_by"] == "region"
    assert report["t_decided"] == 3.0


def test_the_far_side_of_the_flight_line_as_an_outside_region() -> None:
    resolver = MirrorResolver()
    far_side = ((-100.0, -10.0), (150.0, -10.0), (150.0, -200.0), (-100.0, -200.0))
    resolver.add_region(Region(far_side, False, "street side"))
    _, decision = _resolve(resolver, _aperture("straight"), 3.0)
    assert decision.chosen is not None
    assert decision.chosen.world_p == pytest.approx(NODE, abs=0.3)


def test_a_bending_path_resolves_the_mirror_by_the_sequential_test() -> None:
    ap = _aperture("wavy", t0=1.5)  # the pass round the bend's apex
    assert off_line_sigmas2(ap, np.full(len(ap), 0.5), np.ones(len(ap), bool)) > GEOMETRY_CHI2
    resolver = MirrorResolver()
    _, decision = _resolve(resolver, ap, 3.0)
    assert decision.chosen is not None
    assert decision.chosen.world_p == pytest.approx(NODE, abs=0.3)
    report = decision.report
    assert report is not None and str(report["decided_by"]).startswith("ranges")


def test_a_region_the_ranges_contradict_is_reported_and_the_ranges_decide() -> None:
    resolver = MirrorResolver()
    far_away = ((200.0, 200.0), (250.0, 200.0), (250.0, 250.0), (200.0, 250.0))
    resolver.add_region(Region(far_away, True, "wrong plan"))
    _, decision = _resolve(resolver, _aperture("wavy", t0=1.5), 3.0)
    assert decision.contradiction == "wrong plan"
    assert decision.report is not None and decision.report["region_contradicted"] == "wrong plan"
    assert decision.chosen is not None  # the range evidence alone: the bending path decides
    assert decision.chosen.world_p == pytest.approx(NODE, abs=0.3)
    # on a straight line the ranges cannot decide: both are kept, the contradiction said
    _, straight = _resolve(MirrorResolver(resolver.regions), _aperture("straight"), 3.0)
    assert straight.chosen is None and straight.contradiction == "wrong plan"


def test_a_region_for_other_nodes_does_not_apply() -> None:
    resolver = MirrorResolver()
    resolver.add_region(Region(BUILDING, True, "building", applies_to=("someone else",)))
    _, decision = _resolve(resolver, _aperture("straight"), 3.0)
    assert decision.chosen is None


def test_principal_line_of_a_straight_pass() -> None:
    c0, n = principal_line(_aperture("straight").world_c)
    assert c0[1] == pytest.approx(-10.0) and abs(n[1]) == pytest.approx(1.0)
    assert pytest.approx(np.log(99.0)) == WALD_BOUND


# -- the tracker on the simulated testbed ----------------------------------------------------


def _track(**options: object):  # type: ignore[no-untyped-def]
    """10 s of the testbed's six hop1 nodes, tracked online."""
    sc = TrackioScenario(seed=1, duration_s=10.0, n_hop2_static=0, n_hop2_walking=0, **options)
    sim = simulate_trackio(sc)
    return sim, _online(sim.records)


def _online(records: list[Record]) -> OnlineTracker:
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    for batch in iter_rounds(records, 1 / 6):
        tracker.update(batch)
    return tracker


def test_straight_flight_with_the_building_region_enters_every_node_on_its_side() -> None:
    sim, tracker = _track(uav_path="straight", region=True)
    assert any(isinstance(r, Region) for r in sim.records)
    status = {s.node_id: s for s in tracker.status()}
    hop1 = [n.id for n in sim.nodes if n.group.startswith("hop1")]
    for node_id in hop1:
        st = status[node_id]
        assert st.state == "tracking", st.reason
        assert st.mirror is not None and st.mirror["decided_by"] == "region"
        chosen = st.mirror["chosen"]
        assert isinstance(chosen, list) and chosen[1] > 0.0  # inside the building, y > 0


def test_straight_flight_without_a_region_keeps_both_hypotheses_and_says_so() -> None:
    _, tracker = _track(uav_path="straight")
    hop1 = [s for s in tracker.status() if s.node_id[0] in "sw"]
    assert len(hop1) == 6 and all(s.state == "pending" for s in hop1)  # none on a guessed side
    kept = [s for s in hop1 if "mirror hypotheses kept" in s.reason]
    assert len(kept) >= 4
    assert all(s.mirror is not None and len(s.mirror["hypotheses"]) == 2 for s in kept)  # type: ignore[arg-type]


def test_a_contradicting_region_is_warned_about_and_the_bending_path_decides() -> None:
    sim, _ = _track()  # WAVY
    wrong = Region(((0.0, -12.0), (50.0, -12.0), (50.0, -60.0), (0.0, -60.0)), True, "wrong")
    tracker = _online([*sim.records[:4], wrong, *sim.records[4:]])
    assert any("region wrong contradicts the ranges" in w for w in tracker.frontend.warnings())
    assert tracker.frontend.counts["entry attempts whose ranges contradict a region"] >= 1
    hop1 = [s for s in tracker.status() if s.node_id[0] in "sw"]
    assert len(hop1) == 6 and all(s.state == "tracking" for s in hop1)


# -- the command line ------------------------------------------------------------------------


def test_simulate_with_region_writes_the_building_and_the_bench_prints_its_rows(
    tmp_path: Path,
) -> None:
    runner = CliRunner()
    out = tmp_path / "sim"
    args = ["simulate", "trackio", "--out", str(out), "--duration", "2", "--region"]
    assert runner.invoke(app, args).exit_code == 0
    regions = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    regions = [r for r in regions if r["type"] == "region"]
    assert regions == [record_to_json(building_region(TrackioScenario(region=True)))]
    result = runner.invoke(
        app, ["bench", "mirror", "--seeds", "1", "--duration", "6", "--radio", "clean"]
    )
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert [line.split()[1:4] for line in lines[3:]] == [
        ["straight", "+", "region"],
        ["straight", "no", "region"],
        ["wavy", "no", "region"],
    ]


def test_on_a_line_a_candidate_and_its_exact_reflection_are_judged_as_a_pair() -> None:
    ap = _aperture("straight")
    sol = solve_lv(ap, float(ap.t_s.mean()), z_fixed=7.6, static=True)
    assert sol is not None
    c0, n = principal_line(ap.world_c)
    image = reflected(sol, c0, n)
    assert image.world_p[1] == pytest.approx(-20.0 - sol.world_p[1])
    assert image.cov[0, 1] == pytest.approx(-sol.cov[0, 1])
    assert image.cost == sol.cost and image.inconsistency() == sol.inconsistency()
    pair = symmetric([sol], c0, n)
    assert [round(float(c.world_p[1])) for c in pair] == [8, -28]
