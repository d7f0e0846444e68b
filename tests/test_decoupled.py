"""The decoupled online tracker: the UAV's own graph, node shards, other graphs' nodes as priors."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig, load_config
from fgloc.core.errors import WorkerError
from fgloc.core.records import Anchor, Fix, Peer, Range
from fgloc.estimator.chains import ExternalState, MotionModel
from fgloc.estimator.decoupled import DecoupledTracker
from fgloc.estimator.delta import AddResult
from fgloc.estimator.frontend import Frontend
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.graphpool import ProcessPool
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import evaluate
from fgloc.pipeline.loop import SYSTEMS
from tests.helpers import anchors_square, simulated_testbed, static_ranges

DURATION_S = 40.0


def _run(tracker: OnlineTracker | DecoupledTracker, seed: int = 3) -> dict:  # type: ignore[type-arg]
    sim = simulated_testbed(seed=seed, duration_s=DURATION_S)
    estimates = [e for r in iter_rounds(sim.records, 1 / 6) for e in tracker.update(r).estimates]
    return evaluate(estimates, sim.truth, (0.0, DURATION_S)).by_group()


@pytest.fixture(scope="module")
def runs():  # type: ignore[no-untyped-def]
    decoupled = DecoupledTracker(load_config(), plugins=SYSTEMS)
    return _run(OnlineTracker(load_config(), plugins=SYSTEMS)), _run(decoupled), decoupled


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
    / 0.88 / 1.25: the nodes no longer correct the UAV), in95 0.96 / 0.90 / 0.80 / 0.75.
    At 2bddf4c, with the mirror resolved at entry (which enters a node about 1 s later in
    this engine) and turn handling that loosens the motion at a turn, this seed gives
    0.94 / 1.04 / 1.82 / 1.89 m, in95 0.85 / 0.80 / 0.62 / 0.68: a loss on this seed that
    the five-seed benchmark does not show on typical (README, `fgloc bench trackio`)."""
    joint, decoupled, _ = runs
    bounds = {"hop1-static": 1.1, "hop1-walking": 1.2, "hop2-static": 2.1, "hop2-walking": 2.2}
    for group, bound in bounds.items():
        assert decoupled[group].h_median < bound, group
        assert decoupled[group].coverage > joint[group].coverage - 0.03, group
        assert decoupled[group].in95_h > 0.55, group
    assert decoupled["uav"].h_median < 0.45


def test_the_uav_has_its_own_graph_and_the_nodes_a_shard(runs) -> None:  # type: ignore[no-untyped-def]
    _, _, tracker = runs
    uav_graph = tracker.graph_of["uav"]
    assert tracker.graphs[uav_graph].upstream
    assert tracker.graphs[uav_graph].nodes == {"uav"}
    shards = {tracker.graph_of[n] for n in tracker.graph_of if n != "uav"}
    assert len(shards) == 1  # nine nodes: one shard, joint among themselves
    assert tracker.pool.graphs[uav_graph].builder.chains.keys() == {"uav"}
    (shard,) = shards
    assert "uav" not in [s.node_id for s in tracker.pool.graphs[shard].status()]


def test_shards_of_one_node_each_still_track_every_node_through_considered_peers() -> None:
    cfg = load_config()
    cfg.online.shard_nodes = 1
    tracker = DecoupledTracker(cfg, plugins=SYSTEMS)
    res = _run(tracker)
    assert tracker.counts()["graphs: node shards"] == 9
    # measured when written: 1.00 / 1.10 / 2.60 m (a hop2 node then sees every hop1 node as
    # another graph's, at the last round's state); 1.43 m static since the marginalisation
    # grid counts cells from its origin (issue 24). One-node shards are erratic from seed to
    # seed (static 0.81 / 2.19 / 4.88 m on seeds 3 / 4 / 5 before it): the bounds guard that
    # every node stays tracked, not the accuracy of this layout
    for group, bound in (("hop1-static", 1.8), ("hop1-walking", 1.8), ("hop2-static", 4.0)):
        assert res[group].h_median < bound, group
    assert tracker.counts().get("used: range", 0) > 0


def test_a_range_between_two_nodes_not_placed_yet_is_counted_not_used() -> None:
    tracker = DecoupledTracker(EstimatorConfig(), plugins=SYSTEMS)
    tracker.update([Anchor("a0", (0.0, 0.0, 0.0)), Range(1.0, "x", "y", 3.0, 0.1)])
    assert tracker.counts()["unused: range between two nodes not yet localised"] == 1
    assert tracker.graphs == []


@pytest.mark.integration  # worker processes
def test_graphs_in_two_worker_processes_give_the_same_estimates_as_in_one() -> None:
    """The same to far below a millimetre. Not to the bit: two runs of the same workers
    differ by 1e-10 m already (Eigen's vectorised loops take another path for another
    alignment of the heap), and such differences grow to 1e-6 m over a run."""
    sim = simulated_testbed(seed=3, duration_s=15.0)
    runs = []
    for workers in (1, 2):
        cfg = load_config()
        cfg.online.workers = workers
        cfg.online.shard_nodes = 4  # three shards and the UAV's graph over the workers
        with DecoupledTracker(cfg, plugins=SYSTEMS) as tracker:
            estimates = [
                e for r in iter_rounds(sim.records, 1 / 6) for e in tracker.update(r).estimates
            ]
            runs.append((estimates, tracker.counts()))
    (one, counts_one), (two, counts_two) = runs
    assert counts_one["graphs: node shards"] == 3
    assert counts_one == counts_two
    assert [(e.id, e.t) for e in one] == [(e.id, e.t) for e in two]
    # measured: up to 3.2e-5 m on 31 of 1710 positions in some CI runs, 0 in others
    np.testing.assert_allclose([e.xyz for e in one], [e.xyz for e in two], rtol=0, atol=1e-4)
    cov_one = [e.cov for e in one if e.cov is not None]
    cov_two = [e.cov for e in two if e.cov is not None]
    # the covariances to 1e-5 m² (a σ of 0.07 m to 1e-4 m): in one CI run 32 of 5130 entries
    # differed by up to 9e-7 m² (relative 8e-5 on small off-diagonals), with the positions
    np.testing.assert_allclose(cov_one, cov_two, rtol=1e-5, atol=1e-5)


def _sigmas(records: list, ids: tuple[str, ...]) -> tuple[dict[str, np.ndarray], DecoupledTracker]:  # type: ignore[type-arg]
    tracker = DecoupledTracker(load_config(), plugins=SYSTEMS)
    rows: dict[str, list[tuple[float, float]]] = {n: [] for n in ids}
    for rnd in iter_rounds(records, 1 / 6):
        for e in tracker.update(rnd).estimates:
            if e.id in rows and e.cov is not None:
                rows[e.id].append((e.t, float(np.sqrt(e.cov[0][0] + e.cov[1][1]))))
    return {n: np.array(r) for n, r in rows.items()}, tracker


def _median_between(rows: np.ndarray, lo: float, hi: float) -> float:
    inside = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
    return float(np.median(rows[inside, 1]))


def test_a_uav_losing_gps_for_30_s_grows_its_covariance_and_the_nodes_say_so() -> None:
    """Seed 3, measured when written: UAV sigma 0.55 m before, 0.97 m in the outage, 0.66 m
    after; s1's 0.71, 1.07, 0.79 m."""
    sim = simulated_testbed(seed=3, duration_s=70.0)
    records = [r for r in sim.records if not (isinstance(r, Fix) and 30.0 <= r.t < 60.0)]
    sigma, tracker = _sigmas(records, ("uav", "s1"))
    for node in ("uav", "s1"):
        before, during = _median_between(sigma[node], 20, 30), _median_between(sigma[node], 40, 60)
        after = _median_between(sigma[node], 62, 70)
        assert during > 1.3 * before, node
        assert after < 0.85 * during, node
    assert all(s.state in ("tracking", "anchor") for s in tracker.status())


def test_a_uav_graph_without_data_for_30_s_drops_what_needs_it_and_recovers() -> None:
    """No fix and no beacon range for 30 s: the UAV's graph loses it, the nodes' ranges to
    it are counted as dropped (no state to consider), and everything re-enters after."""
    sim = simulated_testbed(seed=3, duration_s=80.0)

    def cut(r: object) -> bool:
        in_gap = 25.0 <= getattr(r, "t", -1.0) < 55.0
        beacon = isinstance(r, Range) and "uav" in (r.a, r.b) and "beacon" in r.a + r.b
        return in_gap and (isinstance(r, Fix) or beacon)

    sigma, tracker = _sigmas([r for r in sim.records if not cut(r)], ("uav", "s1"))
    counts = tracker.counts()
    assert counts["dropped: measurement naming another graph's node with no state"] > 100
    assert sigma["uav"][:, 0].max() > 75.0 and sigma["s1"][:, 0].max() > 75.0  # back
    states = {s.node_id: s.state for s in tracker.status()}
    assert states["uav"] == "tracking" and states["s1"] == "tracking"


def test_a_node_ranging_nodes_of_other_shards_every_round_stays_tracked() -> None:
    """Shards of two nodes: the hop2 nodes range hop1 nodes of other shards every round
    (a node hopping between clusters), each range used once, by the less certain end."""
    cfg = load_config()
    cfg.online.shard_nodes = 2
    tracker = DecoupledTracker(cfg, plugins=SYSTEMS)
    res = _run(tracker)
    assert tracker.counts()["graphs: node shards"] == 5
    # 1.45 m when written; 2.36 m at 2bddf4c (see the test above), still tracked
    assert res["hop2-static"].h_median < 2.7
    assert res["hop2-static"].coverage > 0.8


def test_a_node_ranging_only_anchors_is_tracked() -> None:
    anchors = anchors_square()
    records = [*anchors, *static_ranges("tag", (7.0, 11.0, 1.5), anchors, np.arange(0, 20, 0.2))]
    tracker = DecoupledTracker(EstimatorConfig(), plugins=SYSTEMS)
    estimates = [e for r in iter_rounds(records, 1 / 6) for e in tracker.update(r).estimates]
    last = [e for e in estimates if e.id == "tag"][-1]
    assert np.linalg.norm(np.subtract(last.xyz[:2], (7.0, 11.0))) < 0.1
    assert tracker.counts()["graphs: node shards"] == 1


def test_a_fix_of_an_anchor_is_counted_and_ranges_to_it_still_count() -> None:
    anchors = anchors_square()
    records = [*anchors, *static_ranges("tag", (7.0, 11.0, 1.5), anchors, np.arange(0, 20, 0.2))]
    records.insert(60, Fix(3.0, "a0", (0.0, 0.0, 0.0), 1.0))
    tracker = DecoupledTracker(EstimatorConfig(), plugins=SYSTEMS)
    for r in iter_rounds(records, 1 / 6):
        tracker.update(r)
    counts = tracker.counts()
    assert counts["unused: fix of an anchor"] == 1
    assert counts["graphs: UAV"] == 0
    assert "dropped: measurement naming another graph's node with no state" not in counts


def test_records_before_any_node_are_counted() -> None:
    tracker = DecoupledTracker(EstimatorConfig(), plugins=SYSTEMS)
    tracker.update([Peer(0.5, "x", "y", 3.0, None, None, 0.1)])
    assert tracker.counts()["unused: peer records before any node"] == 1


def test_a_node_that_left_frees_its_slot_and_is_reported_once() -> None:
    sim = simulated_testbed(seed=3, duration_s=40.0)

    def names_s1(r: object) -> bool:
        return "s1" in (getattr(r, "a", None), getattr(r, "b", None), getattr(r, "id", None))

    records = [r for r in sim.records if not (names_s1(r) and getattr(r, "t", 0.0) > 12.0)]
    tracker = DecoupledTracker(load_config(), plugins=SYSTEMS)
    for r in iter_rounds(records, 1 / 6):
        tracker.update(r)
    assert "s1" not in tracker.graph_of
    assert [s.state for s in tracker.status() if s.node_id == "s1"] == ["lost"]


class ExplodingFrontend(Frontend):
    """Raises on a range naming `boom` (a fault inside a worker's graph)."""

    def ingest(self, record: object) -> None:  # type: ignore[override]
        if isinstance(record, Range) and "boom" in (record.a, record.b):
            raise RuntimeError("boom")
        super().ingest(record)  # type: ignore[arg-type]


@pytest.mark.integration  # worker processes
def test_a_graph_failing_in_a_worker_is_a_typed_error_and_the_pool_still_closes() -> None:
    sim = simulated_testbed(seed=3, duration_s=6.0)
    cfg = load_config()
    cfg.online.workers = 2
    cfg.online.shard_nodes = 4
    tracker = DecoupledTracker(cfg, policy=ExplodingFrontend, plugins=SYSTEMS)
    rounds = list(iter_rounds(sim.records, 1 / 6))
    for r in rounds[:20]:
        tracker.update(r)
    with pytest.raises(WorkerError, match="boom"):
        tracker.update([Range(rounds[20][-1].t, "s1", "boom", 3.0, 0.1)])  # type: ignore[union-attr]
    with pytest.raises(WorkerError, match="failed earlier"):
        tracker.update(rounds[21])
    tracker.close()
    assert isinstance(tracker.pool, ProcessPool) and tracker.pool.alive() == 0
