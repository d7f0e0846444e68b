"""One frame over time for a network without anchors (fgloc issue 27): `FrameHold`, the
weighted fits it uses, and `solve_epochs` with it."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np

from fgloc.core.records import Estimate
from fgloc.eval.align import fit_rigid, fit_yaw
from fgloc.sim.locate3d import small_scenario
from fgloc.systems.locate3d.frames import FrameHold
from fgloc.systems.locate3d.network import solve_epochs


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_a_weighted_fit_ignores_what_has_no_weight() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-5, 5, (8, 3))
    R, t = _rz(0.4), np.array([1.0, -2.0, 0.5])
    moved = points @ R.T + t
    moved[0] += [3.0, 0.0, 0.0]  # one point that went its own way
    weights = np.ones(8)
    weights[0] = 0.0
    for fit in (fit_rigid, fit_yaw):
        R_fit, t_fit = fit(points, moved, weights=weights)
        assert np.allclose(R_fit, R) and np.allclose(t_fit, t)
        R_all, _ = fit(points, moved)
        assert not np.allclose(R_all, R, atol=1e-3)  # unweighted, the stray point pulls


def _epoch(t: float, xyz: np.ndarray) -> list[Estimate]:
    return [
        Estimate(t, f"n{k}", tuple(p), None, extra={"frame": "local:0"}) for k, p in enumerate(xyz)
    ]


def test_the_frame_of_the_first_epoch_is_kept_while_a_node_walks() -> None:
    """Each epoch's solution in a frame of its own (turned and shifted at random), one node
    walking: the held estimates are where the nodes are in the first epoch's frame."""
    rng = np.random.default_rng(5)
    true = rng.uniform(0, 8, (10, 3))
    hold, counts = FrameHold(), Counter[str]()
    for epoch in range(20):
        true[0] += [0.7, 0.0, 0.0] if epoch else 0.0  # n0 walks
        R, t = _rz(rng.uniform(-np.pi, np.pi)), rng.uniform(-10, 10, 3)
        if epoch == 0:  # the first epoch's frame is the truth's
            R, t = np.eye(3), np.zeros(3)
        gauge = (true + rng.normal(0, 0.02, true.shape)) @ R.T + t
        poses = {f"n{k}": gtsam.Pose3(gtsam.Rot3(R), p) for k, p in enumerate(gauge)}
        held, moved = hold.hold(
            _epoch(float(epoch), gauge), poses, {f"n{k}" for k in range(10)}, counts
        )
        xyz = np.array([e.xyz for e in held])
        assert np.max(np.linalg.norm(xyz - true, axis=1)) < 0.1
        assert np.allclose(moved["n3"].translation(), xyz[3])
        assert np.allclose(moved["n3"].rotation().matrix(), np.eye(3), atol=0.02)
    assert counts["local frames begun (no node of theirs seen before)"] == 1
    assert counts["local frames held over epochs"] == 19


def test_a_frame_with_too_few_nodes_seen_to_turn_it_is_shifted() -> None:
    hold, counts = FrameHold(), Counter[str]()
    xyz = np.array([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0]])
    hold.hold(_epoch(0.0, xyz), {}, set(), counts)
    held, _ = hold.hold(_epoch(1.0, xyz + [2.0, -1.0, 0.0]), {}, set(), counts)  # on a line
    assert np.allclose([e.xyz for e in held], xyz)
    assert counts["local frames held by a shift only (too few nodes to turn)"] == 1


def test_a_world_frame_is_left_alone() -> None:
    hold = FrameHold()
    ests = [Estimate(0.0, "a", (1.0, 2.0, 3.0), None, extra={"frame": "world"})]
    for _ in range(3):
        out, _ = hold.hold(ests, {}, set(), Counter())
        assert out == ests


def _scores(seed: int, hold_frames: bool) -> tuple[float, float]:
    sim = small_scenario(seed, 10, 0, "typical", 30, 3)
    truth = {(tr.t, tr.id): np.array(tr.xyz) for tr in sim.truth}
    results = solve_epochs(sim.records, hold_frames=hold_frames)
    est = [np.array([e.xyz for e in r.estimates]) for r in results]
    true = [np.array([truth[(e.t, e.id)] for e in r.estimates]) for r in results]

    def aligned(e: np.ndarray, t: np.ndarray) -> np.ndarray:
        R, shift = fit_rigid(e, t)
        return np.linalg.norm(e @ R.T + shift - t, axis=1)

    shape = np.median(np.concatenate([aligned(e, t) for e, t in zip(est, true, strict=True)]))
    tracks = np.median(aligned(np.concatenate(est), np.concatenate(true)))
    return float(shape), float(tracks)


def test_a_walking_room_without_anchors_keeps_one_frame() -> None:
    """Three of ten nodes walk and nothing is anchored: with the frame held the tracks after
    one rigid fit are within 1.5x of each epoch's own shape (1.1-1.3x measured on seeds
    1-3), and without it they are metres off (the gauge's node walks)."""
    shape, tracks = _scores(1, True)
    assert tracks < 1.5 * shape
    _, unheld = _scores(1, False)
    assert unheld > 5 * tracks


def test_an_anchored_room_is_not_moved() -> None:
    sim = small_scenario(2, profile="typical", epochs=4)
    held = solve_epochs(sim.records)
    free = solve_epochs(sim.records, hold_frames=False)
    assert [r.estimates for r in held] == [r.estimates for r in free]


def test_bench_prints_the_held_and_the_unheld_frame() -> None:
    from fgloc.bench.frames import format_frames, frames_bench

    rows = frames_bench([1], ["typical"], walkers=(3,), epochs=10)
    text = format_frames(rows)
    held = next(line for line in text.splitlines() if line.startswith("typical  held"))
    unheld = next(line for line in text.splitlines() if line.startswith("typical  unheld"))
    ratio = lambda line: float(line.split()[-2])  # noqa: E731
    assert ratio(held) < 1.5 < ratio(unheld)


def test_cli_simulates_a_room_without_anchors_and_holds_its_frame(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    runner = CliRunner()
    sim, net = tmp_path / "sim", tmp_path / "net"
    result = runner.invoke(
        app, ["simulate", "locate3d", "--out", str(sim), "--anchors", "0", "--epochs", "15"]
    )
    assert result.exit_code == 0 and "0 anchor(s)" in result.output
    assert all(json.loads(line)["type"] != "anchor" for line in (sim / "log.jsonl").open())
    assert runner.invoke(app, ["network", str(sim / "log.jsonl"), "--out", str(net)]).exit_code == 0
    status = json.loads((net / "status.json").read_text())
    assert status["counts"]["local frames held over epochs"] == 14
    result = runner.invoke(
        app, ["eval", str(net / "estimates.jsonl"), str(sim / "truth.jsonl"), "--align", "rigid"]
    )
    rms = float(result.output.split("rms ")[1].split(" m")[0])  # one fit over every epoch
    assert result.exit_code == 0 and rms < 0.15
