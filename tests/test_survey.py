"""Anchors that survey themselves (issue 26 item 6): the biased range's Jacobians, the solver
on layouts whose answer is known, the log's ranges gathered, the records written and used,
and bad requests refused with the typed error."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Range, TwrOverheard
from fgloc.estimator.pairranges import PairRange, RangeTable, los_level
from fgloc.estimator.survey import KnownPoint, survey_anchors
from fgloc.io.logformat import read_log, write_log
from fgloc.pipeline.survey import (
    anchor_records,
    gather,
    read_anchors,
    survey_records,
    with_anchors,
)
from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc
from tests.helpers import one_line_error, run_main

# a layout that is not flat: heights 0.5-3 m over 20 x 15 m
LAYOUT = {
    "A": (0.0, 0.0, 2.5),
    "B": (20.0, 0.0, 2.8),
    "C": (20.0, 15.0, 2.2),
    "D": (0.0, 15.0, 0.5),
    "E": (10.0, 7.0, 3.0),
    "F": (5.0, 11.0, 1.0),
    "G": (15.0, 4.0, 0.8),
}


def _pairs(bias: float = 0.0, layout: dict = LAYOUT, long_pair: tuple = ()) -> list[PairRange]:
    out = []
    names = sorted(layout)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d = float(np.linalg.norm(np.subtract(layout[a], layout[b]))) + bias
            if (a, b) == long_pair:
                d += 1.5
            out.append(PairRange(a, b, d, 0.02, 100))
    return out


def _known(*names: str, layout: dict = LAYOUT) -> dict[str, KnownPoint]:
    return {m: KnownPoint(layout[m]) for m in names}


def _flat_pairs(seed: int) -> tuple[dict, list[PairRange]]:
    """The layout with every height within 1 cm of 2.5 m, and its pairs with 2 cm noise."""
    flat = {m: (p[0], p[1], 2.5 + 0.01 * (i % 2)) for i, (m, p) in enumerate(LAYOUT.items())}
    rng = np.random.default_rng(seed)
    pairs = [
        PairRange(p.a, p.b, p.range_m + float(rng.normal(0, 0.02)), 0.02, 100)
        for p in _pairs(layout=flat)
    ]
    return flat, pairs


def test_exact_ranges_with_a_common_bias_give_the_layout_and_the_bias() -> None:
    survey = survey_anchors(_pairs(bias=0.12), _known("A", "B", "C"), heights=None)
    # three known points leave the mirror through their plane: the heights' rule picks one,
    # and says the ranges did not
    assert not survey.decided
    assert survey.bias_m == pytest.approx(0.12, abs=2e-3)
    k = np.array([LAYOUT[m] for m in "ABC"])
    normal = np.cross(k[1] - k[0], k[2] - k[0])
    normal /= np.linalg.norm(normal)

    def mirrored(p: tuple) -> np.ndarray:
        return np.asarray(p) - 2.0 * float((np.asarray(p) - k[0]) @ normal) * normal

    got = np.array([survey.anchors[m].xyz for m in sorted(LAYOUT)])
    truth = np.array([LAYOUT[m] for m in sorted(LAYOUT)])
    mirror = np.array([mirrored(LAYOUT[m]) for m in sorted(LAYOUT)])
    assert min(np.abs(got - truth).max(), np.abs(got - mirror).max()) < 5e-3


def test_four_known_points_not_in_a_plane_decide_the_mirror() -> None:
    survey = survey_anchors(_pairs(), _known("A", "B", "C", "D", "E"))
    assert survey.decided and survey.reflection == "by the ranges"
    for name, a in survey.anchors.items():
        np.testing.assert_allclose(a.xyz, LAYOUT[name], atol=5e-3)


def test_heights_decide_the_mirror() -> None:
    heights = {m: p[2] for m, p in LAYOUT.items() if m not in "ABC"}
    survey = survey_anchors(_pairs(0.05), _known("A", "B", "C"), heights=heights)
    assert survey.decided and "heights" in survey.reflection
    for name, a in survey.anchors.items():
        np.testing.assert_allclose(a.xyz, LAYOUT[name], atol=5e-3)


def test_a_long_pair_is_weighed_down_and_the_layout_holds() -> None:
    survey = survey_anchors(_pairs(long_pair=("B", "F")), _known("A", "B", "C", "D", "E"))
    assert [(a, b) for a, b, _ in survey.down_weighted] == [("B", "F")]
    assert survey.down_weighted[0][2] == pytest.approx(1.5, abs=0.05)
    for name, a in survey.anchors.items():
        np.testing.assert_allclose(a.xyz, LAYOUT[name], atol=0.02)


def test_a_declared_frame_puts_its_anchors_on_its_axes() -> None:
    survey = survey_anchors(_pairs(), {}, frame=("A", "B", "D"))
    o, x, p = (survey.anchors[m].xyz for m in ("A", "B", "D"))
    np.testing.assert_allclose(o, 0.0, atol=5e-3)
    np.testing.assert_allclose(x[1:], 0.0, atol=5e-3)
    assert x[0] == pytest.approx(np.linalg.norm(np.subtract(LAYOUT["B"], LAYOUT["A"])), abs=5e-3)
    assert p[2] == pytest.approx(0.0, abs=5e-3) and p[1] > 0
    # distances are the layout's
    for a, b in (("C", "E"), ("F", "G")):
        d = np.linalg.norm(survey.anchors[a].xyz - survey.anchors[b].xyz)
        assert d == pytest.approx(np.linalg.norm(np.subtract(LAYOUT[a], LAYOUT[b])), abs=0.01)


def test_a_flat_layout_does_not_claim_its_heights() -> None:
    """Anchors in one plane (heights within 1 cm): ranges cannot place them out of it, and
    their covariance says so along the plane's normal (not along it)."""
    flat, pairs = _flat_pairs(seed=5)
    survey = survey_anchors(pairs, _known("A", "B", "C", layout=flat))
    assert survey.flat_sigma_m > 0.1
    for name in "DEFG":
        cov = survey.anchors[name].cov
        assert np.sqrt(cov[2, 2]) >= survey.flat_sigma_m * 0.99
        assert np.sqrt(max(cov[0, 0], cov[1, 1])) < 0.1


@pytest.mark.parametrize(
    "known,frame,words",
    [
        (("A", "B"), None, "three"),
        (("A", "B", "Z"), None, "Z: no ranges link it"),
        ((), ("A", "B", "Q"), "frame"),
        ((), ("A", "A", "B"), "frame"),
    ],
)
def test_a_survey_without_a_frame_is_a_config_error(known, frame, words) -> None:
    points = {m: KnownPoint(LAYOUT.get(m, (50.0, 50.0, 0.0))) for m in known}
    with pytest.raises(ConfigError, match=words):
        survey_anchors(_pairs(), points, frame=frame)


def test_known_points_on_a_line_are_a_config_error() -> None:
    line = {"A": (0.0, 0.0, 0.0), "B": (10.0, 0.0, 0.0), "C": (20.0, 0.0, 0.0), "D": (5, 8, 1)}
    with pytest.raises(ConfigError, match="line"):
        survey_anchors(_pairs(layout=line), _known("A", "B", "C", layout=line))


def test_range_table_is_bounded_and_keeps_the_median() -> None:
    table = RangeTable(per_pair=64, seed=1)
    rng = np.random.default_rng(2)
    for v in rng.normal(7.0, 0.1, 20_000):
        table.add("b", "a", float(v))
    assert not table.add("a", "a", 1.0)
    assert not table.add("a", "b", float("nan"))
    assert not table.add("a", "b", -1.0)
    (pair,) = table.pairs(mixture=False)
    assert (pair.a, pair.b, pair.count) == ("a", "b", 20_000)
    assert len(table._pairs[("a", "b")].values) == 64
    assert pair.range_m == pytest.approx(7.0, abs=0.05)
    assert pair.spread_m == pytest.approx(0.1, rel=0.3)


@pytest.mark.parametrize("share", [0.0, 0.2, 0.5])
def test_los_level_is_the_line_of_sight_range_under_nlos(share: float) -> None:
    """NLOS lengthens a share of a pair's ranges: the median moves, the mixture's level
    stays at the line-of-sight range (within its noise over the samples)."""
    rng = np.random.default_rng(int(share * 10))
    n = 512
    v = 10.0 + rng.normal(0.0, 0.05, n)
    nlos = rng.random(n) < share
    v[nlos] += rng.exponential(0.4, nlos.sum())
    level, mixture, n_eff = los_level(v)
    assert level == pytest.approx(10.0, abs=0.012)
    assert mixture.sigma_m == pytest.approx(0.05, rel=0.25)
    assert n_eff == pytest.approx(n * (1 - share), rel=0.2)
    if share >= 0.5:
        assert np.median(v) - 10.0 > 0.04


def test_gather_counts_an_exchange_once_and_takes_only_anchor_pairs() -> None:
    ex = TwrOverheard(1.0, "t1", "A", "B", 2e-3, 18e-3, 18e-3, 2e-3, 2e-3, 18e-3)
    again = TwrOverheard(1.0001, "t2", "A", "B", 2e-3, 18e-3, 18e-3, 2e-3, 2e-3, 18e-3)
    records = [
        Anchor("C", (0.0, 0.0, 0.0)),
        ex,
        again,
        Range(2.0, "A", "C", 5.0),
        Range(2.0, "A", "x", 3.0),
    ]
    gathered = gather(records)
    assert gathered.counts["exchanges"] == 1 and gathered.counts["exchanges heard again"] == 1
    pairs = gathered.table.pairs(among=gathered.anchor_ids())
    assert [(p.a, p.b) for p in pairs] == [("A", "B"), ("A", "C")]


@lru_cache(maxsize=1)
def _atrium():
    return simulate_pnploc(PnplocScenario(seed=1, space="atrium", duration_s=4.0))


def test_a_simulated_atrium_is_surveyed_from_its_own_exchanges() -> None:
    """Three corners known, heights given: every anchor within 5 cm (measured: 2.2 cm at
    most over 20 s, `fgloc bench survey`)."""
    out = _atrium()
    known = ["A1", "A3", "A7"] if "A7" in out.space.anchors else sorted(out.space.anchors)[:3]
    survey, gathered = survey_records(out.overheard, known, heights=True)
    assert gathered.counts["exchanges"] > 100
    for name, a in survey.anchors.items():
        assert np.linalg.norm(a.xyz - np.asarray(out.space.anchors[name])) < 0.05, name


def test_anchor_records_round_trip_and_replace_the_logs(tmp_path: Path) -> None:
    survey = survey_anchors(_pairs(0.05), _known("A", "B", "C"))
    path = tmp_path / "anchors.jsonl"
    write_log(path, anchor_records(survey))
    back, report = read_anchors(path)
    assert report.bad == 0
    assert sorted(back) == sorted(LAYOUT)
    for name, rec in back.items():
        np.testing.assert_allclose(rec.xyz, survey.anchors[name].xyz, atol=1e-5)
        np.testing.assert_allclose(rec.extra["cov"], survey.anchors[name].cov, atol=1e-8)
        assert rec.sigma == pytest.approx(survey.anchors[name].sigma_m, abs=1e-6)
    log = [Anchor("A", (9.0, 9.0, 9.0)), Anchor("Z", (1.0, 1.0, 1.0)), Range(1.0, "A", "Z", 3.0)]
    merged = list(with_anchors(log, back))
    anchors = [r for r in merged if isinstance(r, Anchor)]
    assert sorted(a.id for a in anchors) == [*sorted(LAYOUT), "Z"]
    assert next(a for a in anchors if a.id == "A").xyz == back["A"].xyz
    assert merged[-1] == log[-1]


def test_cli_survey_writes_anchors_and_refuses_a_users_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _atrium()
    log = tmp_path / "log.jsonl"
    write_log(log, out.overheard)
    target = tmp_path / "anchors.jsonl"
    known = ",".join(sorted(out.space.anchors)[:3])
    argv = ["survey", str(log), "--out", str(target), "--known", known, "--heights"]
    assert run_main(argv, monkeypatch) == 0
    lines = [json.loads(x) for x in target.read_text().splitlines()]
    assert {x["id"] for x in lines} == set(out.space.anchors)
    assert all(x["type"] == "anchor" and len(x["cov"]) == 3 for x in lines)
    assert run_main(argv, monkeypatch) == 0  # its own earlier output is replaced
    gz = tmp_path / "anchors.jsonl.gz"
    assert run_main([*argv[:3], str(gz), *argv[4:]], monkeypatch) == 0
    assert sorted(read_anchors(gz)[0]) == sorted(out.space.anchors)
    capsys.readouterr()
    mine = tmp_path / "mine.jsonl"
    mine.write_text("my notes\n")
    bad = ["survey", str(log), "--out", str(mine), "--known", known]
    assert run_main(bad, monkeypatch) == 2
    one_line_error(capsys)
    assert mine.read_text() == "my notes\n"
    assert run_main(["survey", str(log), "--out", str(target)], monkeypatch) == 2
    one_line_error(capsys, "--known")
    records, _ = read_log(log)
    assert records  # the input is untouched


def test_the_bench_picks_corners_and_prints_both_levels_side_by_side() -> None:
    from fgloc.bench.survey import corners, format_survey, format_survey_summary, survey_bench

    square = {"a": (0.0, 0.0, 2.0), "b": (10.0, 0.0, 2.0), "c": (10.0, 8.0, 2.0), "m": (5, 4, 2)}
    square |= {"d": (0.0, 8.0, 2.0)}
    assert corners(square) == ["a", "b", "c"]
    rows = survey_bench(["atrium"], ["typical"], [1], 4.0, levels=("mixture", "median"))
    assert [(r.mode, r.levels) for r in rows] == [
        ("ranges", "mixture"),
        ("ranges", "median"),
        ("heights", "mixture"),
        ("heights", "median"),
    ]
    assert all(r.d3_max < 0.1 for r in rows if r.mode == "heights")
    text = format_survey(rows, 4.0)
    assert "median" in text and "mixture" in text
    summary = format_survey_summary(rows)
    assert len(summary.splitlines()) == 3 + 4  # title, headings, rule, one line per group


def test_nearly_collinear_or_coincident_anchors_are_a_config_error_not_a_crash() -> None:
    near = dict(LAYOUT) | {"A": (0.0, 0.0, 2.0), "B": (10.0, 0.002, 2.0), "C": (20.0, 0.0, 2.0)}
    with pytest.raises(ConfigError, match="line"):
        survey_anchors(_pairs(layout=near), _known("A", "B", "C", layout=near))
    same = dict(LAYOUT) | {"B": LAYOUT["A"]}
    with pytest.raises(ConfigError):
        survey_anchors(_pairs(layout=same), {}, frame=("A", "B", "C"))


def test_a_declared_frame_takes_no_heights() -> None:
    with pytest.raises(ConfigError, match="no known points and no heights"):
        survey_anchors(_pairs(), {}, frame=("A", "B", "D"), heights={"E": 3.0})


def test_four_known_points_decide_when_both_reflections_meet() -> None:
    survey = survey_anchors(_pairs(0.03), _known("A", "B", "C", "D"))
    assert survey.decided and survey.reflection.startswith("by the ranges")
    for name, a in survey.anchors.items():
        np.testing.assert_allclose(a.xyz, LAYOUT[name], atol=5e-3)


def test_a_flat_layout_without_heights_is_undetermined() -> None:
    flat, pairs = _flat_pairs(seed=7)
    survey = survey_anchors(pairs, _known("A", "B", "C", layout=flat))
    assert not any(survey.anchors[m].determined for m in "DEFG")
    assert all(survey.anchors[m].determined for m in "ABC")


def test_too_many_anchors_is_a_config_error() -> None:
    from fgloc.estimator.survey import SurveyConfig

    with pytest.raises(ConfigError, match="at most 5"):
        survey_anchors(_pairs(), _known("A", "B", "C"), config=SurveyConfig(max_anchors=5))


def test_gather_keeps_a_bounded_number_of_pairs(monkeypatch: pytest.MonkeyPatch) -> None:
    import fgloc.pipeline.survey as ps

    monkeypatch.setattr(ps, "MAX_PAIRS", 3)
    anchors = [Anchor(f"N{i}", (float(i), 0.0, 0.0)) for i in range(6)]
    ranges = [Range(1.0, f"N{i}", f"N{j}", float(j - i)) for i in range(6) for j in range(i + 1, 6)]
    gathered = gather([*anchors, *ranges, Range(2.0, "N0", "N1", 1.0)])
    assert gathered.table.size == 3
    assert gathered.counts["range records"] == 4  # three pairs, one of them twice
    assert gathered.counts["ranges of pairs beyond the first 3 (dropped)"] == 12


def test_with_anchors_says_when_a_survey_moves_an_anchor_or_names_none() -> None:
    said: list[str] = []
    survey = {"A": Anchor("A", (0.0, 0.0, 0.0)), "B": Anchor("B", (5.0, 0.0, 0.0))}
    log = [Anchor("A", (3.0, 0.0, 0.0)), Anchor("B", (5.2, 0.0, 0.0)), Range(1.0, "A", "t", 2.0)]
    list(with_anchors(log, survey, said.append))
    assert said == ["anchor A: the survey puts it 3.00 m from the log's record"]
    said.clear()
    list(with_anchors([Range(1.0, "x", "y", 2.0)], survey, said.append))
    assert said and "none of the surveyed anchors' ids" in said[0]


def test_a_file_of_bad_lines_says_so(tmp_path: Path) -> None:
    from fgloc.pipeline.survey import survey_log

    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "range", "t": 0, "a": "A", "b": "B", "range": 1e9}\nnot json\n')
    with pytest.raises(ConfigError, match="no anchor records, 2 bad lines skipped"):
        read_anchors(bad)
    with pytest.raises(ConfigError, match="nothing to survey from, 2 bad lines skipped"):
        survey_log(bad, ["A", "B", "C"])
