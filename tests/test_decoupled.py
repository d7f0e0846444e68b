"""The decoupled online tracker: the UAV's own graph, node shards, other graphs' nodes as priors."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgloc.config import EstimatorConfig, load_config
from fgloc.estimator.decoupled import DecoupledTracker
from fgloc.estimator.graph import AddResult, ExternalState, GraphBuilder, MotionModel
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval import evaluate
from fgloc.measurements import Anchor, Range
from tests.helpers import simulated_testbed

DURATION_S = 40.0


def _run(tracker: OnlineTracker | DecoupledTracker, seed: int = 3) -> dict:  # type: ignore[type-arg]
    sim = simulated_testbed(seed=seed, duration_s=DURATION_S)
    estimates = [e for r in iter_rounds(sim.records, 1 / 6) for e in tracker.update(r).estimates]
    return evaluate(estimates, sim.truth, (0.0, DURATION_S)).by_group()


@pytest.fixture(scope="module")
def runs():  # type: ignore[no-untyped-def]
    decoupled = DecoupledTracker(load_config())
    return _run(OnlineTracker(load_config())), _run(decoupled), decoupled


def test_a_range_to_another_graph_s_node_is_a_prior_point_with_its_covariance() -> None:
    builder = GraphBuilder(EstimatorConfig())
    builder.add_anchor("a0", np.zeros(3), None)
    builder.start_chain(
        "n",
        1.0,
        np.array([5.0, 0, 0]),
        np.zeros(3),
        np.eye(3),
        0.1,
        MotionModel.constant(0.1, 0.01),
    )
    cov = np.diag([0.25, 0.16, 0.09])
    uav = ExternalState("uav", 1.0, np.array([0.0, 4.0, 0]), np.array([1.0, 0, 0]), cov)
    builder.externals.put("uav", uav)
    builder.take(1.0)
    assert builder.add_range(1.5, "n", "uav", 6.0, 0.1) == AddResult.ADDED
    delta = builder.take(1.5)
    priors = [
        delta.factors.at(i)
        for i in range(delta.factors.size())
        if isinstance(delta.factors.at(i), gtsam.PriorFactorPoint3)
    ]
    (prior,) = priors
    key = prior.keys()[0]
    np.testing.assert_allclose(prior.prior(), [0.5, 4.0, 0.0])  # moved on by its velocity
    np.testing.assert_allclose(np.linalg.inv(prior.noiseModel().information()), cov, atol=1e-9)
    assert delta.stamps[key] == 1.5  # marginalised with the range's own window
    assert gtsam.Symbol(key).chr() == ord("e")


def test_decoupled_accuracy_and_consistency_on_the_testbed(runs) -> None:  # type: ignore[no-untyped-def]
    """Seed 3, measured when written: decoupled 0.73 / 0.86 / 1.21 / 1.35 m (joint 0.55 / 0.71
    / 0.88 / 1.25: the nodes no longer correct the UAV), in95 0.96 / 0.90 / 0.80 / 0.75."""
    joint, decoupled, _ = runs
    bounds = {"hop1-static": 0.85, "hop1-walking": 1.0, "hop2-static": 1.4, "hop2-walking": 1.55}
    for group, bound in bounds.items():
        assert decoupled[group].h_median < bound, group
        assert decoupled[group].coverage > joint[group].coverage - 0.03, group
        assert decoupled[group].in95_h > 0.65, group
    assert decoupled["uav"].h_median < 0.45


def test_the_uav_has_its_own_graph_and_the_nodes_a_shard(runs) -> None:  # type: ignore[no-untyped-def]
    _, _, tracker = runs
    uav_graph = tracker.graph_of["uav"]
    assert tracker.graphs[uav_graph].upstream
    assert tracker.graphs[uav_graph].nodes == {"uav"}
    shards = {tracker.graph_of[n] for n in tracker.graph_of if n != "uav"}
    assert len(shards) == 1  # nine nodes: one shard, joint among themselves
    assert tracker.pool.graphs[uav_graph].builder.chains.keys() == {"uav"}
    ids = [s.node_id for s in tracker.status()]
    assert len(ids) == len(set(ids))
    (shard,) = shards
    assert "uav" not in [s.node_id for s in tracker.pool.graphs[shard].status()]


def test_shards_of_one_node_each_still_track_every_node_through_considered_peers() -> None:
    cfg = load_config()
    cfg.online.shard_nodes = 1
    tracker = DecoupledTracker(cfg)
    res = _run(tracker)
    assert tracker.counts()["graphs: node shards"] == 9
    for group in ("hop1-static", "hop1-walking", "hop2-static"):
        assert res[group].h_median < 2.0, group
    assert tracker.counts().get("used: range", 0) > 0


def test_a_range_between_two_nodes_not_placed_yet_is_counted_not_used() -> None:
    tracker = DecoupledTracker(EstimatorConfig())
    tracker.update([Anchor("a0", (0.0, 0.0, 0.0)), Range(1.0, "x", "y", 3.0, 0.1)])
    assert tracker.counts()["unused: range between two nodes not yet localised"] == 1
    assert tracker.graphs == []


def test_graphs_in_two_worker_processes_give_the_same_estimates_as_in_one() -> None:
    """The same to rounding: covariances differ in the last bit between processes."""
    sim = simulated_testbed(seed=3, duration_s=15.0)
    runs = []
    for workers in (1, 2):
        cfg = load_config()
        cfg.online.workers = workers
        cfg.online.shard_nodes = 4  # three shards and the UAV's graph over the workers
        with DecoupledTracker(cfg) as tracker:
            estimates = [
                e for r in iter_rounds(sim.records, 1 / 6) for e in tracker.update(r).estimates
            ]
            runs.append((estimates, tracker.counts()))
    (one, counts_one), (two, counts_two) = runs
    assert counts_one["graphs: node shards"] == 3
    assert counts_one == counts_two
    assert [(e.id, e.t) for e in one] == [(e.id, e.t) for e in two]
    np.testing.assert_allclose([e.xyz for e in one], [e.xyz for e in two], rtol=0, atol=1e-9)
    cov_one = [e.cov for e in one if e.cov is not None]
    cov_two = [e.cov for e in two if e.cov is not None]
    np.testing.assert_allclose(cov_one, cov_two, rtol=0, atol=1e-9)
