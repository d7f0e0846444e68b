"""The Rerun view of a peer network: its pure parts (colours, link kinds, the subsample a
city is drawn with, the axes' length, the truth at an epoch) and a saved recording of a
planned 60-node network and of the room."""

from __future__ import annotations

import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np

from fgloc.core.records import Measure, Peer, Truth
from fgloc.sim.locate3d import Layout, network_scenario, small_scenario
from fgloc.systems.locate3d.network import NetworkResult, solve_network
from fgloc.systems.locate3d.plan import EdgePlan, plan_edges
from fgloc.systems.locate3d.rigidity import Determinacy, RigidGroup
from fgloc.viz import network_style as style

TINY = Layout("tiny", (50.0, 50.0, 10.0), 60, 4, 20.0)


@lru_cache(maxsize=1)
def planned_tiny() -> tuple[NetworkResult, list[Peer], EdgePlan, list[Truth]]:
    """60 nodes, 4 anchors, the plan measured: a reference group and several floating."""
    scenario = network_scenario(TINY, 1)
    plan = plan_edges(scenario.candidates(), scenario.anchors)
    records = scenario.records([(m.a, m.b) for m in plan.measures])
    peers = [r for r in records if isinstance(r, Peer)]
    return solve_network(records), peers, plan, scenario.truth()


def _groups(floating: int) -> Determinacy:
    groups = [RigidGroup(0, {"a"}, set(), True), RigidGroup(7, {"z"}, set(), True)]
    groups += [RigidGroup(10 + k, {f"f{k}"}, set(), False) for k in range(floating)]
    return Determinacy(groups=groups)


def test_reference_groups_share_one_calm_colour_and_each_floating_group_has_its_own() -> None:
    colours = style.group_colours(_groups(16))
    assert colours[0] == colours[7] == style.REFERENCE
    floating = [colours[10 + k] for k in range(16)]
    assert len(set(floating)) == 16 and style.REFERENCE not in floating
    rgb = np.array(floating, dtype=float)
    gaps = np.linalg.norm(rgb[:, None] - rgb[None, :], axis=2) + np.eye(16) * 1e3
    assert gaps.min() > 25.0  # told apart on screen, not just by a unit of rounding
    to_calm = np.linalg.norm(rgb - np.array(style.REFERENCE), axis=1)
    to_anchor = np.linalg.norm(rgb - np.array(style.ANCHOR), axis=1)
    assert to_calm.min() > 60.0 and to_anchor.min() > 40.0


def test_links_are_sorted_into_angles_range_only_tree_and_critical() -> None:
    peers = [
        Peer(0.0, "a", "b", 3.0, 0.1, 0.0),  # a saw b
        Peer(0.0, "b", "a", 3.0),  # b did not see a: still a link with angles
        Peer(0.0, "c", "b", 4.0),
        Peer(0.0, "b", "c", 4.0),
        Peer(0.0, "d", "c", 5.0),
    ]
    plan = EdgePlan(
        [Measure("b", "a", {"weight": 1.0}), Measure("c", "d", {"critical": True})], 1, 1.0, 1
    )
    links = style.classify_links(peers, plan)
    assert links.angles == [("a", "b")]
    assert sorted(links.range_only) == [("b", "c"), ("c", "d")]
    assert links.tree == [("a", "b")] and links.critical == [("c", "d")]
    assert style.classify_links(peers).tree == []


def test_the_subsample_keeps_every_planned_and_critical_link() -> None:
    pairs = [(f"n{k}", f"n{k + 1}") for k in range(1000)]
    links = style.LinkSets(
        angles=pairs[:600], range_only=pairs[600:], tree=pairs[::7], critical=pairs[3::50]
    )
    drawn, left_out = style.downsample_links(links, limit=300, seed=2)
    measured = set(drawn.angles) | set(drawn.range_only)
    assert len(measured) == 300 and left_out == 700
    assert drawn.tree == links.tree and drawn.critical == links.critical
    assert links.planned <= measured  # the measured planned links are drawn too
    assert set(drawn.angles) <= set(links.angles)
    assert set(drawn.range_only) <= set(links.range_only)
    assert style.downsample_links(links, limit=1000) == (links, 0)


def test_axes_scale_with_the_spacing_of_the_nodes() -> None:
    rng = np.random.default_rng(1)
    room = rng.uniform(0, 1, (10, 3)) * [6.0, 8.0, 2.2]
    city = rng.uniform(0, 1, (30_000, 3)) * [3800.0, 3800.0, 200.0]
    flat = room * [1.0, 1.0, 0.0]
    assert 0.3 < style.axis_length(room) < 1.0  # spacing about 2.2 m
    assert 8.0 < style.axis_length(city) < 20.0  # spacing about 46 m
    assert 0.05 < style.axis_length(flat) < style.axis_length(room)


def test_truth_is_taken_at_the_epoch_or_the_latest() -> None:
    truth = [Truth(t, "n1", (t, 0.0, 0.0)) for t in (0.0, 1.0, 2.0)]
    assert style.truth_at(truth, 0.9)["n1"].t == 1.0
    assert style.truth_at(truth, None)["n1"].t == 2.0


def test_the_summary_counts_groups_undetermined_nodes_and_link_kinds() -> None:
    result, peers, plan, _ = planned_tiny()
    assert result.rigidity is not None
    links = style.classify_links(peers, plan)
    n = len(result.estimates)
    text = style.summary_markdown(result.rigidity, n, 4, 7, 0, links, 12)
    floating = result.counts["rigid groups floating (not tied to the reference)"]
    assert floating > 0
    assert (
        f"| rigid groups | {len(result.rigidity.groups)}: 1 reference, {floating} floating |"
        in text
    )
    undetermined = result.counts["nodes not uniquely determined (rigidity)"]
    assert f"| undetermined nodes (in a floating group) | {undetermined} |" in text
    assert f"| critical links | {plan.critical} |" in text
    assert "12 of them left out" in text


def _printed(path: Path, *options: str) -> str:
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run(
        [str(rerun), "rrd", "print", *options, str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout


def test_a_planned_network_is_saved_with_every_layer(tmp_path: Path) -> None:
    from fgloc.viz.rerun_network import show_network
    from fgloc.viz.rerun_viz import RerunTarget

    result, peers, plan, truth = planned_tiny()
    path = tmp_path / "network.rrd"
    show_network(RerunTarget("save", path=str(path)), result, peers, plan, truth)
    assert path.stat().st_size > 50_000
    printed = _printed(path)
    for entity in (
        "/world/nodes ", "/world/undetermined", "/world/anchors", "/world/axes",
        "/world/links/angles", "/world/links/range_only", "/world/plan/tree",
        "/world/plan/critical", "/world/truth ", "/world/truth/error", "/world/covariance",
        "/summary",
    ):  # fmt: skip
        assert entity in printed, entity


def test_epochs_of_the_walking_room_go_on_the_time_timeline(tmp_path: Path) -> None:
    from fgloc.viz.rerun_network import NetworkFrame, show_network_epochs
    from fgloc.viz.rerun_viz import RerunTarget

    room = small_scenario(1, epochs=2)
    frames = []
    for scene in room.epochs:
        records = scene.records()
        peers = [r for r in records if isinstance(r, Peer)]
        frames.append(NetworkFrame(solve_network(records), peers, None, room.truth, scene.t))
    path = tmp_path / "room.rrd"
    show_network_epochs(RerunTarget("save", path=str(path)), frames)
    printed = _printed(path, "-vv")
    assert path.stat().st_size > 20_000
    assert re.search(r"with 2 rows \(.*\) - /world/nodes -", printed)  # one row an epoch
    assert "index_name: time" in printed  # the timeline of every fgloc recording
    assert "Points3D:positions" in printed
