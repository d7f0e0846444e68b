"""Turn labels from the truth and the turn benchmark's scoring."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_a_callers_variance_factor_weakens_the_declared_test() -> None:
    from fgloc.systems.trackio.turns import TurnDetector, TurnTestConfig

    walk = Polyline(((0.0, 5.0), (13.0, 5.0), (13.0, 30.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    cfg = TurnTestConfig(test_every_s=100.0, calibrate=False)  # one test, at the end
    plain, factor = TurnDetector(cfg), TurnDetector(cfg)
    for det in (plain, factor):
        _walk_ranges(det, walk, np.random.default_rng(5), 11.5)
    p = walk.positions(np.array([11.5]))[0]
    v = np.array([0.0, 1.3, 0.0])
    a = plain.test("w", 11.5, p, v)
    b = factor.test("w", 11.5, p, v, variance_factor=1e3)
    assert a is not None and b is None


# -- the test calibrated for the noise it meets ----------------------------------------------


def _nlos_iid(rng: np.random.Generator, n: int) -> np.ndarray:
    """Range errors of the nlos-iid family: sigma 0.1 m, positive excess 0.2..1.5 m on 40 %,
    1 % gross outliers."""
    e = rng.normal(0.0, 0.1, n)
    e += (rng.random(n) < 0.4) * rng.uniform(0.2, 1.5, n)
    return e + (rng.random(n) < 0.01) * rng.uniform(1.0, 20.0, n)


def _one_window(detector, walk, errors: np.ndarray, t_end: float, sigma_m: float = 0.1):  # type: ignore[no-untyped-def]
    """`t_end` s of 6 Hz ranges from a passing UAV and two beacons with the given errors (in
    time order, the three links' interleaved), then one test at the end with the truth as
    the prediction."""
    beacons = [np.array([0.0, -20.0, 2.0]), np.array([30.0, -15.0, 3.0])]
    times = np.arange(0.0, t_end, 1 / 6)
    k = 0
    for t in times:
        p = walk.positions(np.array([t]))[0]
        uav = np.array([-10.0 + UAV_SPEED_MPS * t, -10.0, 8.0])
        for link, other in enumerate((uav, *beacons)):
            r = float(np.linalg.norm(p - other) + errors[k])
            detector.add("w", float(t), other, r, sigma_m, str(link))
            k += 1
    t = float(times[-1])
    p = walk.positions(np.array([t]))[0]
    v = (walk.positions(np.array([t + 0.05]))[0] - p) / 0.05
    return detector.test("w", t, p, v)


def _alarms(scale: bool, noise, trials: int, p_false: float) -> int:  # type: ignore[no-untyped-def]
    from fgloc.systems.trackio.turns import TurnDetector, TurnTestConfig

    walk = Polyline(((0.0, 5.0), (40.0, 5.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    rng = np.random.default_rng(11)
    cfg = TurnTestConfig(p_false=p_false, calibrate=scale)
    return sum(
        _one_window(TurnDetector(cfg), walk, noise(rng, 3 * 31), 5.1) is not None
        for _ in range(trials)
    )


def test_heavy_tailed_nlos_keeps_the_tests_false_alarm_rate() -> None:
    # at a level of 10 % a test, 40 windows of straight walking: about 4 alarms at most
    # when the test is calibrated; scored at the declared sigma, NLOS makes turns of most
    assert _alarms(True, _nlos_iid, 40, 0.1) <= 8
    assert _alarms(False, _nlos_iid, 40, 0.1) > 20


def test_a_wrong_sigma_keeps_the_tests_false_alarm_rate() -> None:
    def wide(rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.normal(0.0, 0.3, n)  # three times the declared 0.1 m

    assert _alarms(True, wide, 40, 0.1) <= 8


def test_a_turn_is_found_through_heavy_tailed_nlos() -> None:
    from fgloc.systems.trackio.turns import TurnDetector

    walk = Polyline(((0.0, 5.0), (13.0, 5.0), (13.0, 30.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    rng = np.random.default_rng(12)
    found = sum(
        _one_window(TurnDetector(), walk, _nlos_iid(rng, 3 * 72), 12.0) is not None
        for _ in range(10)
    )
    # two seconds after the corner: the evidence in every link
    assert found >= 7


def test_the_robust_scale_and_dispersion_of_gaussian_residuals_are_one() -> None:
    from fgloc.systems.trackio.turns import huber_dispersion, robust_scale

    x = np.random.default_rng(1).normal(0.0, 1.0, 20_000)
    assert robust_scale(x) == pytest.approx(1.0, abs=0.03)
    assert huber_dispersion(x) == 1.0  # 0.92 for k = 2, never bolder than Gaussian
    assert robust_scale(3.0 * x) == pytest.approx(3.0, rel=0.03)
    heavy = x + 20.0 * (np.random.default_rng(2).random(len(x)) < 0.3)  # 30 % far out
    assert huber_dispersion(heavy) > 1.5


def _nlos_episodes(rng: np.random.Generator, n: int) -> np.ndarray:
    """sigma 0.1 m and, per link, an NLOS excess of 0.2..1.5 m on 40 % of episodes of 1.5 s
    (9 ranges of each link)."""
    links, per = 3, 9
    episodes = -(-n // (links * per))
    excess = (rng.random((episodes, links)) < 0.4) * rng.uniform(0.2, 1.5, (episodes, links))
    steps = np.repeat(excess, per, axis=0)[: -(-n // links)].reshape(-1)[:n]
    return rng.normal(0.0, 0.1, n) + steps


def test_persisting_nlos_weakens_the_evidence_by_its_own_correlation() -> None:
    from fgloc.systems.trackio.turns import window_variance_factor

    rng = np.random.default_rng(3)
    white = rng.normal(0.0, 1.0, 300)
    assert window_variance_factor(white, np.arange(300) % 3) == pytest.approx(1.0, abs=0.4)
    steps = np.repeat(rng.normal(0.0, 1.0, 30), 10) + 0.1 * white  # each link's, in episodes
    assert window_variance_factor(steps, np.zeros(300)) > 5.0
    assert _alarms(True, _nlos_episodes, 40, 0.1) <= 8


def test_one_link_drifting_alone_is_no_turn() -> None:
    from fgloc.systems.trackio.turns import TurnDetector, TurnTestConfig

    walk = Polyline(((0.0, 5.0), (40.0, 5.0)), 1.6, 1.3, closed=False, bob_m=0.0)
    t = np.repeat(np.arange(0.0, 5.1, 1 / 6), 3)
    found = {True: 0, False: 0}
    for seed in range(20):
        errors = np.random.default_rng(seed).normal(0.0, 0.1, 93)
        errors[1::3] += 0.5 * np.maximum(t[1::3] - 2.5, 0.0)  # one beacon's ranges drift
        for coherent in found:
            det = TurnDetector(TurnTestConfig(coherent=coherent))
            found[coherent] += _one_window(det, walk, errors, 5.1) is not None
    assert found[True] == 0 and found[False] >= 4  # the check is what sets it aside
