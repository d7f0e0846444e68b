"""Locate3D's first slice: the peer factor's conventions, and a room of peers with unknown
orientations solved from no prior layout."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from factors.attitude import attitude_factor
from factors.peer import angles_of, body_unit, peer_factor
from fgloc.core.records import Peer
from fgloc.sim.locate3d import small_scenario
from fgloc.systems.locate3d.network import solve_network


def _values(*poses: gtsam.Pose3) -> gtsam.Values:
    values = gtsam.Values()
    for k, pose in enumerate(poses):
        values.insert(k, pose)
    return values


def test_peer_factor_reads_angles_in_the_measuring_nodes_body_frame() -> None:
    """Azimuth and elevation as the log format defines them, in a's body axes with
    world_R_body = Rz(yaw) Ry(pitch) Rx(roll): zero error at the truth, not elsewhere."""
    a = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.1, -0.05), np.array([1.0, 2.0, 3.0]))
    b = gtsam.Pose3(gtsam.Rot3.Ypr(-1.0, 0.0, 0.0), np.array([4.0, -1.0, 3.5]))
    body = a.rotation().unrotate(b.translation() - a.translation())
    az, el = angles_of(body)
    np.testing.assert_allclose(body_unit(az, el) * np.linalg.norm(body), body, atol=1e-12)
    dist = float(np.linalg.norm(body))
    factor = peer_factor(0, 1, dist, az, el, 0.1, 0.05)
    np.testing.assert_allclose(factor.unwhitenedError(_values(a, b)), 0.0, atol=1e-12)
    turned = gtsam.Pose3(gtsam.Rot3.Ypr(0.8, 0.1, -0.05), a.translation())  # 0.1 rad more yaw
    assert np.linalg.norm(factor.unwhitenedError(_values(turned, b))[:2]) == pytest.approx(
        0.1, rel=0.2
    )
    range_only = peer_factor(0, 1, dist, None, None, 0.1, 0.05)
    assert range_only.dim() == 1 and factor.dim() == 3


def test_attitude_factor_sees_tilt_and_not_yaw() -> None:
    tilted = gtsam.Pose3(gtsam.Rot3.Ypr(1.2, 0.05, -0.03), np.zeros(3))
    factor = attitude_factor(0, -0.03, 0.05, 0.01)
    assert np.linalg.norm(factor.unwhitenedError(_values(tilted))) < 1e-12
    other_yaw = gtsam.Pose3(gtsam.Rot3.Ypr(-2.0, 0.05, -0.03), np.zeros(3))
    assert np.linalg.norm(factor.unwhitenedError(_values(other_yaw))) < 1e-12
    more_pitch = gtsam.Pose3(gtsam.Rot3.Ypr(1.2, 0.15, -0.03), np.zeros(3))
    assert np.linalg.norm(factor.unwhitenedError(_values(more_pitch))) == pytest.approx(
        0.1, rel=0.05
    )


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_room_of_peers_is_located_and_oriented_from_no_prior_layout(seed: int) -> None:
    """Measured (seeds 1-3): position median 0.06-0.13 m (largest 0.26 m), heading median
    1.4-2.5° (largest 4.3°)."""
    sim = small_scenario(seed)
    result = solve_network(sim.records)
    position, heading = [], []
    for est in result.estimates:
        truth = sim.poses[est.id]
        position.append(np.linalg.norm(np.subtract(est.xyz, truth.translation())))
        assert est.rpy is not None
        heading.append(abs(np.angle(np.exp(1j * (est.rpy[2] - truth.rotation().yaw())))))
    assert np.median(position) < 0.15 and max(position) < 0.3
    assert np.rad2deg(np.median(heading)) < 2.8 and np.rad2deg(max(heading)) < 6.5
    assert result.counts["peer: range only"] > 0  # angles outside the field of view still count


def test_bad_links_are_counted_and_a_node_without_angles_has_no_heading() -> None:
    sim = small_scenario(1)
    twice = [r for r in sim.records if isinstance(r, Peer)][:3]
    blind = "n10"  # it measures no angles: its own heading is not observed
    records = [
        Peer(r.t, r.a, r.b, r.range, None, None, r.sigma_range, r.sigma_angle)
        if isinstance(r, Peer) and r.a == blind
        else r
        for r in sim.records
    ]
    result = solve_network(records + twice)
    assert result.counts["unused: peer link listed twice (first kept)"] == 3
    est = next(e for e in result.estimates if e.id == blind)
    assert est.rpy is None and est.extra["orientation"] == "undetermined"
    assert np.linalg.norm(np.subtract(est.xyz, sim.poses[blind].translation())) < 0.4


def test_bench_locate3d_prints_the_walking_room_with_and_without_angles() -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    res = CliRunner().invoke(app, ["bench", "locate3d", "--scenario", "small", "--seeds", "1"])
    assert res.exit_code == 0, res.output
    rows = {line.split()[2]: line.split() for line in res.output.splitlines() if "small" in line}
    assert set(rows) == {"all", "range-only"}
    assert float(rows["all"][4]) < 0.1 and float(rows["all"][6]) < 3.0  # m, deg (bench 0.058, 1.5)
    assert float(rows["all"][7]) < 3.5  # whole rotation, deg
    assert rows["all"][11] == "100.0%" and rows["range-only"][11] != "100.0%"


def test_edge_plan_is_the_spanning_tree_that_prefers_angles_short_links_and_anchors() -> None:
    from fgloc.core.records import Candidate
    from fgloc.systems.locate3d.plan import link_weight, plan_edges

    links = [
        Candidate("A1", "A2", 5.0, True, True),  # between anchors: never needed
        Candidate("A1", "x", 10.0, True, False),
        Candidate("A2", "x", 12.0, True, True),  # longer, but with angles: preferred
        Candidate("x", "y", 4.0, True, True),
        Candidate("A1", "y", 3.0, False, False),  # short but NLOS and range only
        Candidate("z", "w", 2.0, True, True),  # a group of its own
    ]
    plan = plan_edges(links, ["A1", "A2"], rigid=False)
    chosen = {tuple(sorted((m.a, m.b))) for m in plan.measures}
    assert chosen == {("A2", "x"), ("x", "y"), ("w", "z")}
    assert plan.components == 2
    assert link_weight(12.0, True, True) < link_weight(10.0, False, True)
    unknown = [Candidate("A1", "x"), Candidate("x", "y", 4.0, True, True)]
    assert {(m.a, m.b) for m in plan_edges(unknown, ["A1"]).measures} == {("x", "y")}
    located = plan_edges(unknown, ["A1"], {"A1": np.zeros(3), "x": np.array([3.0, 4.0, 0.0])})
    assert len(located.measures) == 2


def test_medium_plan_spans_every_node_and_beats_random_trees() -> None:
    """1,000 nodes: a tree of n - anchors links (one vertex for the anchors), lighter than
    any of 20 random spanning trees of the same candidates."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    from fgloc.sim.locate3d import network_scenario
    from fgloc.systems.locate3d.plan import ANCHORS_VERTEX, link_weight, plan_edges

    sim = network_scenario("medium", 1)
    candidates = sim.candidates()
    plan = plan_edges(candidates, sim.anchors)
    tree = [m for m in plan.measures if not m.extra.get("critical") and not m.extra.get("loop")]
    assert plan.components == 1 and len(tree) == len(sim.names) - len(sim.anchors)
    assert len(plan.measures) <= 1.5 * len(sim.names)  # critical and loop links within budget
    anchors = set(sim.anchors)
    names = sorted({ANCHORS_VERTEX} | (set(sim.names) - anchors))
    index = {n: i for i, n in enumerate(names)}
    vertex = lambda n: index[ANCHORS_VERTEX if n in anchors else n]  # noqa: E731
    kept = [c for c in candidates if vertex(c.a) != vertex(c.b)]
    cost = np.array([link_weight(c.range_est or 0.0, c.angle_ok, c.los) for c in kept])
    rng = np.random.default_rng(0)
    for _ in range(20):
        shape = (len(names), len(names))
        random_tree = minimum_spanning_tree(
            coo_matrix(
                (
                    rng.random(len(kept)) + 1e-9,
                    ([vertex(c.a) for c in kept], [vertex(c.b) for c in kept]),
                ),
                shape=shape,
            ).tocsr()
        ).tocoo()
        picked = {(int(i), int(j)) for i, j in zip(random_tree.row, random_tree.col, strict=True)}
        total = sum(
            w
            for c, w in zip(kept, cost, strict=True)
            if (vertex(c.a), vertex(c.b)) in picked or (vertex(c.b), vertex(c.a)) in picked
        )
        assert plan.weight <= total


def test_cli_plans_edges_from_candidate_records(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app
    from fgloc.core.records import Anchor, Candidate, Measure
    from fgloc.io.logformat import read_log, write_log

    log = tmp_path / "candidates.jsonl"
    write_log(
        log,
        [
            Anchor("A1", (0.0, 0.0, 0.0)),
            Candidate("A1", "x", 3.0, True, True),
            Candidate("x", "y", 2.0),
        ],
    )
    out = tmp_path / "plan.jsonl"
    res = CliRunner().invoke(app, ["plan", "edges", str(log), "--out", str(out)])
    assert res.exit_code == 0, res.output
    measures, _ = read_log(out)
    assert {(m.a, m.b) for m in measures if isinstance(m, Measure)} == {("A1", "x"), ("x", "y")}
    empty = tmp_path / "empty.jsonl"
    write_log(empty, [Anchor("A1", (0.0, 0.0, 0.0))])
    assert CliRunner().invoke(app, ["plan", "edges", str(empty), "--out", str(out)]).exit_code != 0


def test_rigidity_rules_place_what_links_determine_and_group_the_rest() -> None:
    from fgloc.systems.locate3d.rigidity import Link, determinacy

    mutual = lambda a, b: Link(a, b, True, True)  # noqa: E731
    links = [
        Link("A1", "A2", True, False),  # A1 sees A2: A1 is oriented
        mutual("A1", "x"),  # A1 sees x: x placed; x sees A1: x oriented
        mutual("x", "y"),  # a chain of bearings carries on
        Link("y", "z"),  # one range only: z is not determined
        Link("z", "w"),
        *(Link(f"q{k}", "t") for k in range(4)),  # four ranges to placed nodes: t placed
        *(mutual("x", f"q{k}") for k in range(4)),
    ]
    state = determinacy(
        ["A1", "A2", "x", "y", "z", "w", "t", "q0", "q1", "q2", "q3"], links, ["A1", "A2"]
    )
    assert {"A1", "x", "y", "t", "q0"} <= state.placed and {"A1", "x", "y"} <= state.oriented
    assert "t" not in state.oriented  # placed by ranges, its heading not seen
    assert sorted(map(sorted, state.open_groups)) == [["w"], ["z"]]  # one range: not rigid
    resected = determinacy(
        ["A1", "A2", "r"], [Link("r", "A1", True), Link("r", "A2", True)], ["A1", "A2"]
    )
    assert "r" in resected.placed and "r" in resected.oriented  # two own bearings to anchors
    local = determinacy(["u", "v"], [mutual("u", "v")], [])
    assert local.placed == {"u", "v"}  # no anchor: a frame of their own


def test_rigid_groups_grown_apart_merge_where_they_share_two_nodes_or_an_oriented_one() -> None:
    from fgloc.systems.locate3d.rigidity import Link, determinacy

    mutual = lambda a, b: Link(a, b, True, True)  # noqa: E731
    chain = [mutual(f"c{k}", f"c{k + 1}") for k in range(6)]
    # anchors far apart, each at one end of a chain of bearings: no rule starts from the
    # anchors (they are not oriented), but the chain, grown in a local frame, holds both
    state = determinacy([f"c{k}" for k in range(7)], chain, ["c0", "c6"])
    assert state.placed == {f"c{k}" for k in range(7)} and not state.open_groups
    assert any(s.kind == "merge" for s in state.steps)
    one = determinacy([f"c{k}" for k in range(7)], chain, ["c0"])
    assert not one.placed - {"c0"}  # one anchor: the chain may turn about it
    assert [len(g) for g in one.open_groups] == [7]  # rigid in itself, floating
    split = [*chain[:3], Link("c3", "c4"), *chain[4:]]
    two = determinacy([f"c{k}" for k in range(7)], split, ["c0", "c6"])
    assert sorted(len(g) for g in two.open_groups) == [3, 4]  # a range only between them


def test_the_plan_adds_critical_links_where_the_tree_leaves_a_node_free() -> None:
    from fgloc.core.records import Candidate
    from fgloc.systems.locate3d.plan import plan_edges

    links = [
        Candidate("A1", "A2", 8.0, True, True),
        Candidate("A1", "x", 5.0, True, True),
        Candidate("x", "y", 0.5, True, False),  # the tree's cheapest way to y: range only
        Candidate("A1", "y", 9.0, True, True),  # longer, angles both ways: critical
    ]
    plan = plan_edges(links, ["A1", "A2"])
    tree = [m for m in plan.measures if not m.extra.get("critical")]
    critical = [(m.a, m.b) for m in plan.measures if m.extra.get("critical")]
    assert {(m.a, m.b) for m in tree} == {("A1", "x"), ("x", "y")} and plan.critical == 2
    assert critical == [("A1", "A2"), ("A1", "y")]  # the anchors oriented, then y tied in


def test_estimates_say_whether_their_node_is_determined() -> None:
    sim = small_scenario(2)
    lonely = Peer(0.0, "n1", "n99", 3.0, None, None, 0.1, None)  # one range only
    result = solve_network([*sim.records, lonely])
    by_id = {e.id: e for e in result.estimates}
    assert by_id["n99"].extra["determined"] is False
    assert all(e.extra["determined"] for i, e in by_id.items() if i != "n99")
    assert result.counts["nodes not uniquely determined (rigidity)"] == 1


def test_a_walking_room_is_tracked_epoch_by_epoch() -> None:
    from fgloc.systems.locate3d.network import solve_epochs

    sim = small_scenario(1, epochs=4)
    results = solve_epochs(sim.records)
    truth = {(t.t, t.id): t.xyz for t in sim.truth}
    assert [r.estimates[0].t for r in results] == [0.0, 1.0, 2.0, 3.0]
    for result in results:
        errors = [np.linalg.norm(np.subtract(e.xyz, truth[(e.t, e.id)])) for e in result.estimates]
        assert np.median(errors) < 0.12 and max(errors) < 0.3  # bench: 0.06 median


def test_the_planned_medium_network_is_located_from_no_prior_layout() -> None:
    """1,000 nodes, 4 anchors, only the planned links (at most 1.5 a node) measured."""
    from fgloc.sim.locate3d import network_scenario
    from fgloc.systems.locate3d.plan import plan_edges

    sc = network_scenario("medium", 1)
    plan = plan_edges(sc.candidates(), sc.anchors)
    assert plan.loops > 0 and len(plan.measures) <= 1.5 * len(sc.names)
    result = solve_network(sc.records([(m.a, m.b) for m in plan.measures]))
    truth = sc.poses
    errors = [
        np.linalg.norm(np.subtract(e.xyz, truth[e.id].translation())) for e in result.estimates
    ]
    assert np.median(errors) < 3.5  # bench: 2.7 to 2.8 m on seed 1
    assert sum(e.extra["determined"] for e in result.estimates) >= 0.98 * len(result.estimates)


def test_landmark_mds_recovers_a_point_set_up_to_a_rigid_motion() -> None:
    from fgloc.eval.align import fit_rigid
    from fgloc.systems.locate3d.initialize import _landmark_mds

    rng = np.random.default_rng(3)
    points = rng.uniform(0, 50, (40, 3))
    far = np.linalg.norm(points[:12, None] - points[None], axis=2)  # 12 landmarks
    xyz = _landmark_mds(far, list(range(12)))
    turn, shift = fit_rigid(xyz, points, proper=False)  # MDS leaves the mirror image open
    assert np.allclose(xyz @ turn.T + shift, points, atol=1e-6)


def test_a_disconnected_network_is_solved_per_component_each_in_its_frame() -> None:
    room = small_scenario(1)
    far = [
        Peer(
            p.t, "f" + p.a, "f" + p.b, p.range, p.azimuth, p.elevation, p.sigma_range, p.sigma_angle
        )
        for p in small_scenario(2).records
        if isinstance(p, Peer)
    ]
    result = solve_network([*room.records, *far])
    frames = {e.id: e.extra["frame"] for e in result.estimates}
    local = {frames[n] for n in frames if n.startswith("f")}
    assert len(local) == 1 and local.pop().startswith("local:")
    assert all(frames[n] == "world" for n in frames if not n.startswith("f"))
    assert result.counts["components solved in a local frame of their own"] == 1
    assert all(e.extra["determined"] for e in result.estimates)  # in their own frames


def test_contradictory_reciprocal_angles_are_set_aside_and_counted() -> None:
    sim = small_scenario(3)
    records = []
    flipped = False
    for r in sim.records:
        if (
            isinstance(r, Peer)
            and r.elevation is not None
            and r.azimuth is not None
            and abs(r.azimuth) < 0.3
            and abs(r.elevation) < 0.2
            and not flipped
        ):
            back = next(q for q in sim.records if isinstance(q, Peer) and (q.a, q.b) == (r.b, r.a))
            if back.elevation is not None:
                r = Peer(
                    r.t,
                    r.a,
                    r.b,
                    r.range,
                    r.azimuth,
                    r.elevation + 0.8,  # 46 degrees: a wrong peak
                    r.sigma_range,
                    r.sigma_angle,
                )
                flipped = True
        records.append(r)
    result = solve_network(records)
    assert (
        result.counts["peer: reciprocal angles contradict each other, both used as range only"] == 1
    )


def test_cli_simulates_and_locates_a_network(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from fgloc.cli.main import app

    runner = CliRunner()
    sim_dir, out = tmp_path / "sim", tmp_path / "out"
    res = runner.invoke(app, ["simulate", "locate3d", "--out", str(sim_dir), "--epochs", "3"])
    assert res.exit_code == 0, res.output
    with (sim_dir / "log.jsonl").open("a") as log:
        log.write('{"type":"peer","t":1.0,"a":"n1"}\n')  # a broken record: skipped, counted
    res = runner.invoke(app, ["network", str(sim_dir / "log.jsonl"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    status = json.loads((out / "status.json").read_text())
    assert status["epochs"] == 3 and status["read"]["bad"] == 1 and status["determined"] == 21
    assert status["bad_lines"][0]["line"] > 0
    res = runner.invoke(app, ["eval", str(out / "estimates.jsonl"), str(sim_dir / "truth.jsonl")])
    assert res.exit_code == 0, res.output
    assert "anchors (not estimated, not counted in coverage): 3 nodes" in res.output  # the truth's
    cover = [line.split()[-1] for line in res.output.splitlines()[2:4]]
    assert cover == ["100.0%", "100.0%"]  # the anchors no longer count as never covered (57 %)
    bare = tmp_path / "truth-only.jsonl"  # truth without the anchors: the log names them
    lines = (sim_dir / "truth.jsonl").read_text().splitlines()
    bare.write_text("".join(f"{line}\n" for line in lines if '"anchor"' not in line))
    args = ["eval", str(out / "estimates.jsonl"), str(bare), "--log", str(sim_dir / "log.jsonl")]
    assert "coverage): 3 nodes" in runner.invoke(app, args).output
    strict = runner.invoke(
        app, ["network", str(sim_dir / "log.jsonl"), "--out", str(out), "--strict"]
    )
    assert strict.exit_code != 0


def test_the_rigidity_matrix_counts_the_motions_the_links_leave_free() -> None:
    from fgloc.systems.locate3d.rigidity import Link, degrees_of_freedom, rigidity_matrix

    rng = np.random.default_rng(5)
    where = {f"c{k}": rng.uniform(0, 20, 3) for k in range(80)}
    yaw = {n: 0.0 for n in where}
    chain = [Link(f"c{k}", f"c{k + 1}", True, True) for k in range(79)]
    matrix, _ = rigidity_matrix(chain, where, yaw)
    assert degrees_of_freedom(matrix) == 4  # rigid: translation and yaw of the whole
    one_range = [*chain[:40], Link("c40", "c41"), *chain[41:]]
    assert degrees_of_freedom(rigidity_matrix(one_range, where, yaw)[0]) == 4 + 3
    anchored = rigidity_matrix(chain, where, yaw, fixed=["c0", "c79"])[0]
    assert degrees_of_freedom(anchored) == 0  # two anchors fix translation and yaw
    pair = rigidity_matrix([Link("c0", "c1")], where, yaw)[0]
    assert degrees_of_freedom(pair) == 8 - 1


def test_the_rigidity_matrix_agrees_with_the_rules_on_the_small_room() -> None:
    from fgloc.systems.locate3d.network import _links
    from fgloc.systems.locate3d.rigidity import degrees_of_freedom, determinacy, rigidity_matrix

    sim = small_scenario(1)
    peers = [r for r in sim.records if isinstance(r, Peer)]
    links = _links(peers)
    where = {n: p.translation() for n, p in sim.poses.items()}
    yaw = {n: p.rotation().yaw() for n, p in sim.poses.items()}
    state = determinacy(sorted(where), links, sim.anchors)
    assert len(state.placed) == len(where)
    assert degrees_of_freedom(rigidity_matrix(links, where, yaw, fixed=sim.anchors)[0]) == 0
