"""The tag's own filter (`fgloc.systems.pnploc.tag`) and the fleet of them
(`fgloc.systems.pnploc.fleet`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Anchor, Tdoa, TwrOverheard
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.sim.pnploc import PnplocOutput, PnplocScenario, simulate_pnploc
from fgloc.systems.pnploc.fleet import TagFleet
from fgloc.systems.pnploc.overheard import C_MPS, tdoa_from_overheard, tdoas_from_intervals
from fgloc.systems.pnploc.tag import TagFilter


@pytest.fixture(scope="module")
def atrium() -> PnplocOutput:
    return simulate_pnploc(PnplocScenario(space="atrium", radio="clean", duration_s=20, seed=2))


interval = st.floats(1e-4, 2e-2)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(interval, interval, interval, interval, interval, interval),
        min_size=1,
        max_size=8,
    ),
    st.floats(1e-9, 1e-7),
    st.booleans(),
)
def test_vectorised_conversion_is_the_scalar_one(
    rows: list[tuple[float, ...]], rho_s: float, consistent: bool
) -> None:
    """Random intervals (mostly impossible exchanges) and consistent ones: the same TDoAs
    and the same rejections as `tdoa_from_overheard`."""
    if consistent:  # make them one exchange: round trips equal
        rows = [(ra, da, ra + da - db, db, rt1, ra + da - rt1) for ra, da, _, db, rt1, _ in rows]
    anchors = {"A": np.zeros(3), "B": np.array([rho_s * C_MPS, 0.0, 0.0])}
    recs = [TwrOverheard(0.0, "tag", "A", "B", *r) for r in rows]
    tdoa_m, ok = tdoas_from_intervals(np.array(rows), np.full(len(rows), rho_s))
    for rec, value, good in zip(recs, tdoa_m, ok, strict=True):
        scalar = tdoa_from_overheard(rec, anchors)
        assert isinstance(scalar, Tdoa) == bool(good)
        if good:
            assert isinstance(scalar, Tdoa) and value == pytest.approx(scalar.tdoa, abs=1e-9)


def test_the_fleet_tracks_the_atrium_honestly_and_alike_on_two_workers(
    atrium: PnplocOutput,
) -> None:
    """Measured on this run: p75 0.079 m walking and 0.036 m static; 95 % and 100 % of
    truths inside the 95 % ellipses."""
    per_workers = {}
    for workers in (1, 2):
        fleet = TagFleet(EstimatorConfig(), workers)
        try:
            rounds = iter_rounds(atrium.overheard, 1 / 6)
            per_workers[workers] = [e for r in rounds for e in fleet.round(r).estimates]
        finally:
            fleet.close()
    one, two = per_workers[1], per_workers[2]
    key = lambda e: (e.id, e.t)  # noqa: E731
    assert [(e.id, e.t, e.xyz) for e in sorted(one, key=key)] == [
        (e.id, e.t, e.xyz) for e in sorted(two, key=key)
    ]
    result = evaluate(one, atrium.truth)
    p75 = {g: float(np.percentile(e, 75)) for g, e in result.errors_h.items()}
    in95 = {g: float(np.mean(n <= CHI2_95[2])) for g, n in result.nees_h.items()}
    assert p75["mobile"] < 0.095 and p75["static"] < 0.045
    assert 0.9 <= in95["mobile"] <= 1.0 and 0.9 <= in95["static"] <= 1.0
    assert all(e.extra["gdop"] < 1.0 and len(e.extra["anchors"]) >= 4 for e in one)


def test_on_the_tag_from_its_own_messages_to_its_position(atrium: PnplocOutput) -> None:
    """The privacy property: a library call on what one tag heard, nothing else."""
    anchors = {r.id: r.xyz for r in atrium.overheard if isinstance(r, Anchor)}
    mine = [
        r
        for r in atrium.overheard
        if (isinstance(r, TwrOverheard) and r.tag == "static1")
        or (isinstance(r, Altitude) and r.id == "static1")
    ]
    tag = TagFilter(anchors, tag_id="static1")
    estimates = [e for r in iter_rounds(mine, 0.2) if (e := tag.update(r)) is not None]
    truth = next(t.xyz for t in atrium.truth if t.id == "static1")
    assert len(estimates) > 80
    assert np.linalg.norm(np.subtract(estimates[-1].xyz[:2], truth[:2])) < 0.05
    assert tag.counts["entered from TDoAs"] == 1


def test_bad_messages_are_counted_and_too_few_pairs_never_enter() -> None:
    anchors = {"A": (0.0, 0.0, 2.0), "B": (10.0, 0.0, 2.5), "C": (0.0, 10.0, 2.0)}
    tag = TagFilter(anchors, tag_id="t")
    bad = TwrOverheard(1.0, "t", "A", "B", -1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
    stranger = TwrOverheard(1.0, "other", "A", "B", 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
    unknown = Tdoa(1.0, "t", "A", "Z", 1.0)
    assert tag.update([bad, stranger, unknown]) is None
    assert tag.counts["unused: twr_overheard failing the exchange checks"] == 1
    assert tag.counts["unused: not this tag's, or an anchor not known"] == 2
    one_pair = [Tdoa(0.01 * k, "t", "A", "B", 1.0, 0.05) for k in range(300)]  # a hyperbola
    assert tag.update(one_pair) is None and tag.x is None


def test_fgloc_track_runs_the_tag_filter_engine(atrium: PnplocOutput, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app
    from fgloc.io.logformat import read_log, write_log

    log, config = tmp_path / "log.jsonl", tmp_path / "tagfilter.yaml"
    write_log(log, atrium.overheard)
    config.write_text("online:\n  engine: tagfilter\n  workers: 2\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["track", str(log), "--out", str(out), "--config", str(config)])
    assert res.exit_code == 0, res.output
    estimates, report = read_log(out / "estimates.jsonl")
    assert report.bad == 0 and {e.id for e in estimates} == {t.id for t in atrium.tags}
    status = json.loads((out / "status.json").read_text())
    states = {n["id"]: n["state"] for n in status["nodes"]}
    assert all(states[t.id] == "tracking" for t in atrium.tags)
    assert status["counts"]["entered from TDoAs"] == len(atrium.tags)


def _tdoas_at(
    anchors: dict[str, tuple[float, float, float]], world_p: np.ndarray, seconds: float
) -> list[Tdoa]:
    """Noisy TDoAs of a static tag at `world_p` from every anchor pair, 5 rounds a second."""
    rng = np.random.default_rng(7)
    names = sorted(anchors)
    out = []
    for k in range(int(5 * seconds)):
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                pa, pb = np.asarray(anchors[a]), np.asarray(anchors[b])
                true = np.linalg.norm(pb - world_p) - np.linalg.norm(pa - world_p)
                out.append(Tdoa(0.2 * k, "t", a, b, float(true + rng.normal(0, 0.05)), 0.05))
    return out


SQUARE = {
    "A": (0.0, 0.0, 2.0),
    "B": (20.0, 0.0, 2.6),
    "C": (20.0, 20.0, 2.2),
    "D": (0.0, 20.0, 2.8),
}


def test_a_tag_outside_the_anchors_hull_is_flagged_by_its_gdop() -> None:
    inside, outside = TagFilter(SQUARE, tag_id="t"), TagFilter(SQUARE, tag_id="t")
    height = [Altitude(0.0, "t", 1.2, 0.1)]
    for tag, spot in ((inside, (8.0, 12.0, 1.2)), (outside, (70.0, 10.0, 1.2))):
        records = height + _tdoas_at(SQUARE, np.array(spot), 4.0)
        estimates = [e for r in iter_rounds(records, 0.2) if (e := tag.update(r)) is not None]
        last = estimates[-1]
        assert np.linalg.norm(np.subtract(last.xyz[:2], spot[:2])) < 3.0 * np.sqrt(
            last.cov[0][0] + last.cov[1][1]  # type: ignore[index]
        )
        if tag is inside:
            assert last.extra["gdop"] < 2.0 and "poor_geometry" not in last.extra
        else:
            assert last.extra["gdop"] > 5.0 and last.extra["poor_geometry"]
            assert tag.counts["estimates flagged: poor geometry (GDOP over tdoa.max_gdop)"] > 0


def test_a_moved_anchor_is_counted_and_warned_and_two_pairs_say_why_they_wait() -> None:
    tag = TagFilter(SQUARE, tag_id="t")
    tag.update([Anchor("A", (0.0, 0.0, 2.0)), Anchor("B", (25.0, 0.0, 2.6))])
    assert tag.counts == {
        "anchor records repeated": 1,
        "anchor records conflicting (first definition kept)": 1,
    }
    assert "anchor 'B' redefined 5.00 m" in tag.warnings[0]
    two_pairs = [
        r for r in _tdoas_at(SQUARE, np.array([8.0, 12.0, 1.2]), 4.0) if r.a == "A" and r.b in "BC"
    ]
    assert tag.update(two_pairs) is None
    assert tag.status().state == "pending" and "2 anchor pair(s) heard" in tag.status().reason


def test_rerun_shows_each_tags_anchors_and_gdop(tmp_path: Path) -> None:
    import subprocess
    import sys

    from fgloc.core.records import Estimate
    from fgloc.core.results import RoundResult
    from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser

    path = tmp_path / "tags.rrd"
    viz = RerunVisualiser(RerunTarget("save", path=str(path)))
    viz.setup({a: p for a, p in SQUARE.items()}, [])
    flagged = {"anchors": ["A", "B", "C"], "gdop": 7.5, "poor_geometry": True}
    viz.update(RoundResult(1.0, [Estimate(1.0, "t", (70.0, 10.0, 1.2), extra=flagged)]))
    viz.finish()
    viz.close()
    rerun = Path(sys.executable).with_name("rerun")
    printed = subprocess.run(
        [str(rerun), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60
    ).stdout
    assert "/world/tdoa/t" in printed and "/plots/gdop/t" in printed


def test_a_tag_without_heights_and_with_a_corrupt_time_stays_on_track() -> None:
    """Review cases: no altitude records (one round's fit once gave 86 m/s and the filter
    diverged), and one record 1e6 s ahead (it froze the tag there)."""
    import dataclasses

    sim = simulate_pnploc(PnplocScenario(space="atrium", radio="typical", duration_s=20, seed=3))
    records = [r for r in sim.overheard if not isinstance(r, Altitude)]
    k = next(i for i, r in enumerate(records) if isinstance(r, TwrOverheard) and r.t > 5.0)
    records.insert(k, dataclasses.replace(records[k], t=records[k].t + 1e6))  # type: ignore[type-var]
    fleet = TagFleet(EstimatorConfig())
    estimates = [e for r in iter_rounds(records, 1 / 6) for e in fleet.round(r).estimates]
    assert max(e.t for e in estimates) < 21.0
    errors = evaluate(estimates, sim.truth).errors_h
    assert max(float(np.max(e)) for e in errors.values()) < 1.0  # measured 0.41 m
    assert fleet.counts()["unused: tdoa far ahead of the update's other records"] == 1


def test_a_silent_tag_is_reported_lost_and_anchors_are_counted_once(atrium: PnplocOutput) -> None:
    fleet = TagFleet(EstimatorConfig())
    for r in iter_rounds(atrium.overheard, 1 / 6):
        fleet.update(r)
    anchors = [r for r in atrium.overheard if isinstance(r, Anchor)]
    fleet.update(anchors, now=atrium.scenario.duration_s + 60.0)  # told again, a minute on
    states = {s.node_id: s.state for s in fleet.status()}
    assert all(states[t.id] == "lost" for t in atrium.tags)
    assert fleet.counts()["anchor records repeated"] == len(anchors)
