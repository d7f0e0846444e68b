"""The online self-check (`fgloc.estimator.selfcheck`): NLOS alone does not fire it, a node
whose state is wrong does, and the event is in the node's status and `status.json`."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.config import SelfCheckConfig, load_config
from fgloc.core.results import RangeResidual
from fgloc.estimator.selfcheck import SelfCheck
from fgloc.io.logformat import ReadReport
from fgloc.io.writers import status_document
from fgloc.pipeline.loop import run_online
from tests.helpers import simulated_testbed


def _feed(check: SelfCheck, z: np.ndarray, rate_hz: float = 10.0) -> None:
    for i, zi in enumerate(z):
        t = i / rate_hz
        r = RangeResidual(t, "n1", "beacon1", 10.0, 0.0, 0.1, 1.0, 0.1 * zi, 0.1)
        check.observe([r], lambda n: n == "n1")


def test_positive_nlos_and_outliers_do_not_fire_it_and_a_shifted_state_does() -> None:
    rng = np.random.default_rng(0)
    z = rng.standard_normal(200)
    nlos = rng.random(200) < 0.4
    z[nlos] += rng.uniform(2.0, 15.0, nlos.sum())  # 0.2-1.5 m of excess at sigma 0.1 m
    z[rng.random(200) < 0.01] += 100.0  # gross outliers, long
    check = SelfCheck(SelfCheckConfig(), aperture_s=3.0)
    _feed(check, z)
    assert check.inconsistent(19.9, {"n1": -100.0}, ["n1"]) is None
    shifted = SelfCheck(SelfCheckConfig(), aperture_s=3.0)
    _feed(shifted, rng.standard_normal(200) - 3.0)  # a node 3 sigma short on its links
    found = shifted.inconsistent(19.9, {"n1": -100.0}, ["n1"])
    assert found is not None and found.node_id == "n1" and found.statistic > 6.0
    assert "self-check" in found.reason()


def test_a_node_just_entered_is_not_tested() -> None:
    check = SelfCheck(SelfCheckConfig(), aperture_s=3.0)
    _feed(check, np.full(200, -4.0))
    assert check.inconsistent(19.9, {"n1": 15.0}, ["n1"]) is None


@pytest.mark.accuracy  # a 40 s run: 8-18 s
def test_a_motion_model_far_too_tight_is_caught_and_reported_per_node() -> None:
    """The issue's probe: q_move_xy 1e-4 and no turn test left every node 70-160 m off with
    nothing said; the walkers are now re-entered, and status.json says when and why."""
    sim = simulated_testbed(seed=11, duration_s=40.0)
    config = load_config(motion={"q_move_xy": 1.0e-4, "turn_detector": "off"})
    summary = run_online(sim.records, config, ReadReport())
    checked = {s.node_id: s for s in summary.status if s.self_checks}
    assert any(n.startswith("w") for n in checked)
    doc = status_document(summary.status, summary.counts, ReadReport(), {})
    nodes = {n["id"]: n for n in doc["nodes"]}
    for node_id, st in checked.items():
        assert nodes[node_id]["self_checks"] == st.self_checks
        assert "self-check" in str(nodes[node_id]["self_check"]["reason"])


@pytest.mark.accuracy
def test_a_consistent_run_has_no_self_check_event() -> None:
    sim = simulated_testbed(seed=2, duration_s=40.0)
    summary = run_online(sim.records, load_config(), ReadReport())
    assert not [s.node_id for s in summary.status if s.self_checks]
