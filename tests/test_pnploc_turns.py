"""A walking tag's turns from its TDoAs (`fgloc.systems.pnploc.turns`): the shift a round
asks for, the test against the prediction, and the graph engine following a tag that walks
into a room and out again."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import evaluate
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc
from fgloc.systems.pnploc.turns import TdoaTurns, horizontal_shift, shift_fails, turn_q


def _gradients(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    angles = np.random.default_rng(seed).uniform(0, 2 * np.pi, (n, 2))
    g = np.stack(
        [np.cos(angles[:, 0]) - np.cos(angles[:, 1]), np.sin(angles[:, 0]) - np.sin(angles[:, 1])],
        axis=1,
    )
    return g[:, 0], g[:, 1]


def test_the_shift_a_round_asks_for_is_recovered_and_tested() -> None:
    gx, gy = _gradients(30, 1)
    shift = np.array([0.4, -0.2])
    r = gx * shift[0] + gy * shift[1]
    var = np.full(30, 0.15**2)
    found = horizontal_shift(gx, gy, r, var, np.zeros((2, 2)))
    assert found is not None and np.allclose(found[0], shift)
    assert shift_fails(gx, gy, r, var, 0.01 * np.eye(2))  # 0.45 m against 0.1 m of doubt
    assert not shift_fails(gx, gy, r, var, 1.0 * np.eye(2))  # against 1 m it is no turn
    assert horizontal_shift(gx, 0.0 * gy, r, var, np.eye(2)) is None  # y is not fixed


def _round(shift: np.ndarray, late: dict[str, float]) -> tuple[dict, list]:  # type: ignore[type-arg]
    """Ten anchors round the tag at the origin; every pair's TDoA innovation for a tag that
    is `shift` from its prediction, with `late` arrivals (m) of some anchors."""
    angles = np.linspace(0.0, 2 * np.pi, 10, endpoint=False)
    anchors = {
        f"A{k}": np.array([15 * np.cos(a), 15 * np.sin(a), 2.5]) for k, a in enumerate(angles)
    }
    dist = {n: float(np.linalg.norm(p - np.array([*shift, 1.0]))) for n, p in anchors.items()}
    dist0 = {n: float(np.linalg.norm(p - np.array([0.0, 0.0, 1.0]))) for n, p in anchors.items()}
    rows = [
        (a, b, (dist[b] + late.get(b, 0.0) - dist[a] - late.get(a, 0.0)) - (dist0[b] - dist0[a]))
        for a in anchors
        for b in anchors
        if a < b
    ]
    return anchors, rows


def _test(shift: np.ndarray, late: dict[str, float]) -> np.ndarray | None:
    anchors, rows = _round(shift, late)
    turns = TdoaTurns(period_s=0.25)
    spans = [turns.add("t", 0.25 * k / len(rows), a, b, r, 0.1) for k, (a, b, r) in enumerate(rows)]
    spans.append(turns.add("t", 0.25, "A0", "A1", rows[0][2], 0.1))
    assert spans[-2] is None and spans[-1] == pytest.approx((-0.25, 0.25))  # and the round before
    return turns.test("t", anchors, np.array([0.0, 0.0, 1.0]), 0.01)


def test_a_round_that_shifts_the_tag_is_a_turn_and_one_late_anchor_is_not() -> None:
    found = _test(np.array([0.4, -0.2]), {})
    assert found is not None and np.allclose(found, [0.4, -0.2], atol=0.03)
    assert _test(np.array([0.0, 0.0]), {}) is None
    assert _test(np.array([0.0, 0.0]), {"A3": 1.5}) is None  # NLOS behind a wall, one anchor
    assert turn_q(np.array([0.5, 0.0]), 0.5) == pytest.approx(3.0)  # 3 |s|^2 / 2 / T^3


def _mobile_errors(turn_test: bool) -> tuple[np.ndarray, int]:
    sc = PnplocScenario(space="office", duration_s=20.0, n_static=0, noise="gaussian", seed=1)
    sim = simulate_pnploc(sc)
    config = EstimatorConfig.model_validate({"tdoa": {"turn_test": turn_test}})
    tracker = OnlineTracker(config, plugins=SYSTEMS)
    estimates: list[Estimate] = []
    for rnd in iter_rounds(sim.overheard, 0.25):
        estimates += tracker.update(rnd).estimates
    res = evaluate(estimates, sim.truth, (0.0, 20.0)).by_group()
    turns = tracker.frontend.counts["turns detected (a round of TDoAs shifted)"]
    return np.array([res["mobile"].h_p75, res["mobile"].h_p90]), turns


def test_the_graph_follows_a_tag_that_walks_into_a_room_and_out() -> None:
    """The office route reverses at room doors: without the test a constant-velocity walker
    overshoots by metres (20 s, seed 1: p75 / p90 1.04 / 2.58 m), with it it turns
    (0.12 / 0.44 m)."""
    with_test, turns = _mobile_errors(True)
    without, _ = _mobile_errors(False)
    assert turns >= 2
    assert with_test[1] < 0.6 and with_test[1] < 0.5 * without[1]


def test_a_tag_misfits_after_five_rounds_in_a_row_that_keep_under_a_fifth() -> None:
    from fgloc.core.records import Tdoa
    from fgloc.systems.pnploc.misfit import MISFIT_ROUNDS, Misfits

    misfits, fired = Misfits(), []
    for k in range(200):  # 10 TDoAs a round of 0.25 s, 40-49 kept, elsewhere 1 in 10
        t = 0.025 * k
        kept = 40 <= k < 50 or k % 10 == 0
        fired.append(misfits.observe(Tdoa(t, "tag", "A1", "A2", 0.0), kept, 0.25))
    first = fired.index(True)
    # four bad rounds before the good one, which resets the count: the fifth bad round after
    # it fires (a round closes at its first TDoA 0.25 s on)
    assert 50 + 10 * (MISFIT_ROUNDS - 1) <= first <= 50 + 11 * MISFIT_ROUNDS
    assert len(misfits.recent["tag"]) <= 2.0 / 0.025 + 1  # its last ENTRY_WINDOW_S kept


def test_a_tag_made_to_reenter_waits_and_enters_again_from_its_tdoas() -> None:
    from fgloc.systems.pnploc.plugin import PnplocPlugin

    sc = PnplocScenario(space="office", duration_s=8.0, n_static=0, noise="gaussian", seed=2)
    sim = simulate_pnploc(sc)
    tracker = OnlineTracker(EstimatorConfig(), plugins=SYSTEMS)
    plugin = next(p for p in tracker.frontend.plugins if isinstance(p, PnplocPlugin))
    states, done = [], False
    for rnd in iter_rounds(sim.overheard, 0.25):
        tracker.update(rnd)
        status = {s.node_id: s for s in tracker.status()}["tag1"]
        if tracker.now >= 4.0 and not done:
            assert status.state == "tracking"
            plugin.misfits.reenter(tracker.frontend, "tag1", tracker.now)
            status = {s.node_id: s for s in tracker.status()}["tag1"]
            assert status.state == "pending" and status.reason.startswith("re-entering")
            assert len(tracker.frontend.pending["tag1"].tdoas) > 20  # its last 2 s, kept
            done = True
        states.append(status.state)
    assert states[-1] == "tracking" and status.self_checks == 1
    assert (
        tracker.frontend.counts[
            "tags re-entered: their TDoAs stopped fitting (rounds that kept under 20 % of them)"
        ]
        == 1
    )
