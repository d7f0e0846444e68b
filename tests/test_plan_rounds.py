"""Planning in rounds where candidates say nothing of angles (issue 27 item 3): the first
round's tree, the headings its bearings give, the views they predict, the second round, and
the loop through the CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.core.errors import ConfigError
from fgloc.core.records import Attitude, Candidate, Peer
from fgloc.sim.locate3d import FOV_RAD, Layout, NetworkScenario, network_scenario
from fgloc.systems.locate3d.initialize import tilt_of
from fgloc.systems.locate3d.network import solve_network
from fgloc.systems.locate3d.plan import plan_edges
from fgloc.systems.locate3d.rounds import (
    angles_unknown,
    coarse_layout,
    first_round,
    headings,
    next_round,
    predicted_views,
)

# a quarter of the medium network at its density: 250 nodes, reach 30 m
QUARTER = Layout("quarter", (126.0, 126.0, 31.0), 250, 5, 30.0)


def _blind(sc: NetworkScenario) -> list[Candidate]:
    return [replace(c, angle_ok=None) for c in sc.candidates()]


def _in_view(sc: NetworkScenario, a: str, b: str) -> bool:
    i, j = sc.index[a], sc.index[b]
    body = sc.turn[i].T @ (sc.where[j] - sc.where[i])
    return bool(body[0] / np.linalg.norm(body) >= np.cos(FOV_RAD))


def _tilts(records: list) -> dict:  # type: ignore[type-arg]
    return {r.id: tilt_of(r.roll, r.pitch) for r in records if isinstance(r, Attitude)}


def test_the_first_round_is_the_spanning_tree_of_the_longest_links() -> None:
    cands = [
        Candidate("a", "b", 5.0),
        Candidate("b", "c", 5.0),
        Candidate("a", "c", 9.0),
        Candidate("c", "d", 2.0),
        Candidate("d", "x1", 8.0),
        Candidate("d", "x2", 3.0),
    ]
    assert angles_unknown(cands)
    plan = first_round(cands, ["x1", "x2"])
    got = {tuple(sorted((m.a, m.b))) for m in plan.measures}
    # a-c (9) and one of a-b, b-c (5); c-d the only link to d's side; d-x1, not d-x2
    assert ("a", "c") in got and ("c", "d") in got and ("d", "x1") in got
    assert ("d", "x2") not in got and len(got) == 4
    assert all(m.extra["round"] == 1 for m in plan.measures)
    assert plan.components == 1


def test_headings_from_bearings_on_the_true_layout_are_the_true_yaws() -> None:
    sc = network_scenario(QUARTER, seed=3, profile="clean")
    records = sc.records([(m.a, m.b) for m in first_round(_blind(sc), sc.anchors).measures])
    truth = {n: sc.where[k] for k, n in enumerate(sc.names)}
    heads = headings(truth, [r for r in records if isinstance(r, Peer)], _tilts(records))
    assert len(heads.yaw) > 0.3 * len(sc.names)  # the nodes that saw a neighbour
    poses = sc.poses
    err = [
        abs(np.angle(np.exp(1j * (y - poses[n].rotation().yaw())))) for n, y in heads.yaw.items()
    ]
    # clean angles σ 3°, tilt σ 1°: a heading from one or two bearings
    assert np.degrees(np.median(err)) < 3.0
    assert np.degrees(heads.spread_rad) < 5.0


def test_predicted_views_on_true_headings_claim_no_link_outside_the_field_of_view() -> None:
    sc = network_scenario(QUARTER, seed=4, profile="clean")
    cands = _blind(sc)
    records = sc.records([(m.a, m.b) for m in first_round(cands, sc.anchors).measures])
    truth = {n: sc.where[k] for k, n in enumerate(sc.names)}
    heads = headings(truth, [r for r in records if isinstance(r, Peer)], _tilts(records))
    views = predicted_views(cands, truth, heads, _tilts(records))
    claimed = [(a, b) for (a, b), v in views.items() if v]
    wrong = sum(1 for a, b in claimed if not _in_view(sc, a, b))
    possible = sum(1 for (a, b) in views if a in heads.yaw and _in_view(sc, a, b))
    assert wrong <= 0.02 * len(claimed)
    assert len(claimed) > 0.6 * possible  # a margin of 2σ of a few degrees loses little
    assert all(not v for (a, _), v in views.items() if a not in heads.yaw)


def test_the_coarse_layout_puts_nodes_within_metres_from_rough_ranges() -> None:
    sc = network_scenario(QUARTER, seed=5, anchors=8)
    anchors = {a: sc.where[sc.index[a]] for a in sc.anchors}
    layout = coarse_layout(_blind(sc), anchors)
    err = np.linalg.norm(np.array([layout[n] for n in sc.names]) - sc.where, axis=1)
    assert np.median(err) < 8.0  # rough ranges ±20 %, up to 30 m (5.9 m measured)
    for a in sc.anchors:
        assert np.linalg.norm(layout[a] - anchors[a]) < 0.1


def test_views_from_angle_ok_give_the_plan_of_angle_ok_itself() -> None:
    sc = network_scenario(QUARTER, seed=6)
    cands = sc.candidates()
    views = {(a, b): bool(c.angle_ok) for c in cands for a, b in ((c.a, c.b), (c.b, c.a))}
    plain = plan_edges(cands, sc.anchors)
    viewed = plan_edges(cands, sc.anchors, views=views)
    assert [(m.a, m.b) for m in plain.measures] == [(m.a, m.b) for m in viewed.measures]


@pytest.mark.parametrize("seed", [7])
def test_two_rounds_determine_what_one_blind_plan_does_not(seed: int) -> None:
    sc = network_scenario(QUARTER, seed=seed, anchors=6)
    cands = _blind(sc)
    blind = plan_edges(cands, sc.anchors)
    blind_result = solve_network(sc.records([(m.a, m.b) for m in blind.measures]))
    first = first_round(cands, sc.anchors)
    measured = sc.records([(m.a, m.b) for m in first.measures])
    anchors = {a: sc.where[sc.index[a]] for a in sc.anchors}
    second = next_round(cands, anchors, measured)
    done = {tuple(sorted((m.a, m.b))) for m in first.measures}
    new = [(m.a, m.b) for m in second.plan.measures]
    assert not done & {tuple(sorted(p)) for p in new}  # nothing measured twice
    assert len(done) + len(new) <= 2.5 * len(sc.names)
    later = replace(sc, t=0.5)
    result = solve_network(measured + list(later.measure(new)))
    determined = [e for e in result.estimates if e.extra["determined"]]
    assert sum(e.extra["determined"] for e in blind_result.estimates) < 0.1 * len(sc.names)
    assert len(determined) >= 0.85 * len(result.estimates)
    poses = sc.poses
    err = [np.linalg.norm(np.subtract(e.xyz, poses[e.id].translation())) for e in determined]
    assert np.median(err) < 1.5


def test_cli_plans_measures_and_locates_in_two_rounds(tmp_path: Path) -> None:
    runner = CliRunner()
    first = tmp_path / "r1"
    args = ["--scenario", "medium", "--seed", "9", "--anchors", "10", "--angles", "unknown"]
    out = runner.invoke(app, ["simulate", "locate3d", *args, "--out", str(first)])
    assert out.exit_code == 0, out.output
    lines = (first / "candidates.jsonl").read_text().splitlines()
    assert all("angle_ok" not in line for line in lines if '"candidate"' in line)
    out = runner.invoke(
        app, ["plan", "edges", str(first / "candidates.jsonl"), "--out", str(tmp_path / "p1")]
    )
    assert out.exit_code == 0 and "first round" in out.output, out.output
    assert (tmp_path / "p1" / "plan.jsonl").read_text() == (first / "plan.jsonl").read_text()
    out = runner.invoke(
        app,
        [
            "plan",
            "edges",
            str(first / "candidates.jsonl"),
            "--measured",
            str(first / "log.jsonl"),
            "--out",
            str(tmp_path / "p2"),
        ],
    )
    assert out.exit_code == 0, out.output
    second = tmp_path / "r2"
    measure = ["--measure", str(tmp_path / "p2" / "plan.jsonl"), "--out", str(second)]
    out = runner.invoke(app, ["simulate", "locate3d", *args, *measure])
    assert out.exit_code == 0, out.output
    # one round alone leaves the nodes undetermined, and says what to do
    out = runner.invoke(app, ["network", str(first / "log.jsonl"), "--out", str(tmp_path / "n1")])
    assert out.exit_code == 0 and "--measured" in out.output, out.output
    logs = [str(first / "log.jsonl"), str(second / "log.jsonl")]
    out = runner.invoke(app, ["network", *logs, "--out", str(tmp_path / "n2")])
    assert out.exit_code == 0, out.output
    status = json.loads((tmp_path / "n2" / "status.json").read_text())
    assert status["determined"] >= 0.9 * status["estimates"]


def test_a_heading_from_identical_bearings_is_finite() -> None:
    layout = {"a": np.zeros(3), "b": np.array([10.0, 0.0, 0.0]), "c": np.array([0.0, 10.0, 0.0])}
    same = [Peer(0.0, "a", "b", 10.0, 0.2, 0.0, 0.1, 0.05)] * 3
    heads = headings(layout, same + [Peer(0.0, "c", "a", 10.0, 0.1, 0.0, 0.1, 0.05)] * 3, {})
    assert np.isclose(heads.yaw["a"], -0.2) and np.isclose(heads.yaw["c"], -np.pi / 2 - 0.1)
    assert np.isfinite(heads.spread_rad)


def test_measured_links_count_against_the_budget_and_unknown_ones_do_not() -> None:
    sc = network_scenario(QUARTER, seed=6)
    cands = _blind(sc)
    first = first_round(cands, sc.anchors)
    done = {tuple(sorted((m.a, m.b))) for m in first.measures}
    plan = plan_edges(cands, sc.anchors, measured=done, links_per_node=2.0)
    assert len(plan.measures) + len(done) <= 2.0 * len(sc.names)
    assert not done & {tuple(sorted((m.a, m.b))) for m in plan.measures}
    junk = plan_edges(cands, sc.anchors, measured={("a", "a"), ("q", "z")}, links_per_node=2.0)
    alone = plan_edges(cands, sc.anchors, links_per_node=2.0)
    assert [(m.a, m.b) for m in junk.measures] == [(m.a, m.b) for m in alone.measures]


def test_a_measured_log_without_peers_is_refused(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    args = ["simulate", "locate3d", "--scenario", "medium", "--angles", "unknown"]
    runner = CliRunner()
    assert runner.invoke(app, [*args, "--out", str(sim)]).exit_code == 0
    empty = tmp_path / "empty.jsonl"
    empty.write_text('{"type": "anchor", "id": "n1", "xyz": [0, 0, 0]}\n')
    cmd = ["plan", "edges", str(sim / "candidates.jsonl"), "--measured", str(empty)]
    out = runner.invoke(app, [*cmd, "--out", str(tmp_path / "p")])
    assert isinstance(out.exception, ConfigError) and "no peer records" in str(out.exception)
