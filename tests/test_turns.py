"""Turn labels from the truth and the turn benchmark's scoring."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from fgloc.core.records import Truth
from fgloc.sim.trajectories import Polyline
from fgloc.sim.turns import turn_times


def test_the_corners_of_a_walk_are_its_turns() -> None:
    walk = Polyline(((0.0, 0.0), (10.0, 0.0), (10.0, 10.0)), 1.0, 1.0, closed=False, bob_m=0.0)
    t = np.arange(0.0, 19.9, 0.1)
    truth = [Truth(float(s), "w", tuple(p)) for s, p in zip(t, walk.positions(t), strict=True)]
    turns = turn_times(truth)["w"]
    assert len(turns) == 1 and abs(turns[0] - 10.0) < 1.0  # the corner at 10 m, 1 m/s


def test_standing_still_and_walking_straight_have_no_turns() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    straight = [Truth(float(s), "a", (float(s), 0.0, 1.0)) for s in t]
    still = [Truth(float(s), "b", (3.0, 4.0, 1.0)) for s in t]
    assert turn_times(straight + still) == {"a": [], "b": []}


def test_bench_turns_prints_recall_and_false_alarms() -> None:
    from fgloc.cli.main import app

    res = CliRunner().invoke(
        app, ["bench", "turns", "--seeds", "1", "--duration", "20", "--radio", "typical"]
    )
    assert res.exit_code == 0, res.output
    row = next(line.split() for line in res.output.splitlines() if line.startswith("typical"))
    assert int(row[1]) > 0 and row[2].endswith("%")


# -- the likelihood-ratio turn test (fgloc.systems.trackio.turns) --------------------------------

UAV_SPEED_MPS = 5.0
SIGMA_M = 0.15


def _walk_ranges(detector, walk, rng, t_end: float, every_s: float = 1 / 6):  # type: ignore[no-untyped-def]
    """Ranges at 6 Hz from a UAV flying past at 5 m/s and two fixed beacons; the detector's
    tests as they fall due, with the truth as the prediction. Returns the turns found."""
    from fgloc.systems.trackio.turns import TurnDetector

    assert isinstance(detector, TurnDetector)
    beacons = [np.array([0.0, -20.0, 2.0]), np.array([30.0, -15.0, 3.0])]
    found = []
    for t in np.arange(0.0, t_end, every_s):
        p = walk.positions(np.array([t]))[0]
        uav = np.array([-10.0 + UAV_SPEED_MPS * t, -10.0, 8.0])
        for other in (uav, *beacons):
            r = float(np.linalg.norm(p - other) + rng.normal(0.0, SIGMA_M))
            detector.add("w", float(t), other, r, SIGMA_M)
        if detector.due("w", float(t)):
            v = (walk.positions(np.array([t + 0.05]))[0] - p) / 0.05
            turn = detector.test("w", float(t), p, v)
            if turn is not None:
                found.append(turn)
    return found


def test_a_right_angle_turn_is_found_at_its_corner_once() -> None:
    from fgloc.systems.trackio.turns import TurnDetector

    corner_s = 10.0  # 1.3 m/s along x, then along y
    walk = Polyline(((0.0, 5.0), (13.0, 5.0), (13.0, 30.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    found = _walk_ranges(TurnDetector(), walk, np.random.default_rng(3), 16.0)
    assert len(found) == 1
    turn = found[0]
    # found within a second of the corner, the break at most one grid step early
    assert corner_s < turn.t_s <= corner_s + 1.0
    assert corner_s - 0.25 - 1e-9 <= turn.break_t_s <= corner_s
    np.testing.assert_allclose(turn.world_v_before[:2], [1.3, 0.0], atol=0.1)
    before, after = turn.world_v_before[:2], turn.world_v_after[:2]
    cos = before @ after / np.linalg.norm(before) / np.linalg.norm(after)
    assert cos < np.cos(np.deg2rad(45.0))  # the new leg, from under a second of ranges


def test_a_straight_walk_raises_no_turn() -> None:
    from fgloc.systems.trackio.turns import TurnDetector

    walk = Polyline(((0.0, 5.0), (40.0, 5.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    assert _walk_ranges(TurnDetector(), walk, np.random.default_rng(4), 25.0) == []


def test_correlated_range_errors_weaken_the_evidence() -> None:
    from fgloc.systems.trackio.turns import TurnDetector, TurnTestConfig

    walk = Polyline(((0.0, 5.0), (13.0, 5.0), (13.0, 30.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    cfg = TurnTestConfig(test_every_s=100.0)  # one test, at the end
    plain, factor = TurnDetector(cfg), TurnDetector(cfg)
    for det in (plain, factor):
        _walk_ranges(det, walk, np.random.default_rng(5), 11.5)
    p = walk.positions(np.array([11.5]))[0]
    v = np.array([0.0, 1.3, 0.0])
    a = plain.test("w", 11.5, p, v)
    b = factor.test("w", 11.5, p, v, variance_factor=1e3)
    assert a is not None and b is None
