"""The online tracker and the batch smoother on the simulated testbed and on bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgloc.core.config import load_config
from fgloc.core.errors import NoAnchorsError
from fgloc.core.records import Range
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import SYSTEMS, require_reference, run_online
from tests.helpers import anchors_square, simulated_testbed, static_ranges

DURATION_S = 40.0


@pytest.fixture(scope="module")
def online_run():  # type: ignore[no-untyped-def]
    sim = simulated_testbed(seed=3, duration_s=DURATION_S)
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    rounds = [tracker.update(r) for r in iter_rounds(sim.records, 1 / 6)]
    return sim, tracker, rounds


def test_online_tracks_every_node_within_tolerance(online_run) -> None:  # type: ignore[no-untyped-def]
    sim, tracker, rounds = online_run
    estimates = [e for r in rounds for e in r.estimates]
    res = evaluate(estimates, sim.truth, (0.0, DURATION_S)).by_group()
    assert res["uav"].h_median < 0.6
    assert res["hop1-static"].h_median < 1.5
    assert res["hop1-walking"].h_median < 1.5
    assert res["hop2-static"].h_median < 2.5
    assert all(s.state in ("tracking", "anchor") for s in tracker.status())


def test_online_estimates_are_causal_and_carry_covariance(online_run) -> None:  # type: ignore[no-untyped-def]
    _, _, rounds = online_run
    for r in rounds:
        for e in r.estimates:
            assert e.t <= r.t + 1e-9
    with_cov = [e for r in rounds for e in r.estimates if e.cov is not None]
    assert len(with_cov) > 0.9 * sum(len(r.estimates) for r in rounds)
    cov = np.array(with_cov[-1].cov)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_online_memory_is_bounded(online_run) -> None:  # type: ignore[no-untyped-def]
    _, tracker, _ = online_run
    lag = tracker.config.online.lag_s + 2 * tracker.config.online.marginalize_every_s
    for chain in tracker.builder.chains.values():
        assert chain.newest.t - chain.keyframes[0].t <= lag + 1.0
    window = tracker.backend.smoother.getLinearizationPoint().size()
    assert window < 2000


def test_batch_is_better_than_online_on_the_same_log(online_run) -> None:  # type: ignore[no-untyped-def]
    sim, _, rounds = online_run
    online = evaluate([e for r in rounds for e in r.estimates], sim.truth, (0.0, DURATION_S))
    batch = BatchSmoother(load_config(), plugins=SYSTEMS).smooth(sim.records)
    smoothed = evaluate(batch.estimates, sim.truth, (0.0, DURATION_S))
    pooled = lambda res: np.median(np.concatenate(list(res.errors_h.values())))  # noqa: E731
    assert pooled(smoothed) < pooled(online)
    assert all(e.cov is not None for e in batch.estimates)


def test_the_batch_windowed_causal_pass_solves_the_same_graph_as_the_whole_history() -> None:
    """The causal pass on a 3 s window (states leave it all along; 10 s by default) hands the
    final solve every state with the value it left with, and the final solve lands where the
    whole-history pass's does (the same data, weighed again at the solution)."""
    sim = simulated_testbed(seed=3, duration_s=30.0)
    config = load_config()

    def smoothed(lag_s: float) -> tuple[dict[tuple[float, str], np.ndarray], dict[str, int]]:
        batch = config.batch.model_copy(update={"causal_lag_s": lag_s})
        smoother = BatchSmoother(config.model_copy(update={"batch": batch}), plugins=SYSTEMS)
        result = smoother.smooth(sim.records)
        graph, start = smoother.final_graph()
        assert all(start.exists(k) for k in graph.keyVector())  # every state has a start
        return {(e.t, e.id): np.array(e.xyz) for e in result.estimates}, result.counts

    window, counts = smoothed(3.0)
    whole, _ = smoothed(0.0)
    assert "final solve: a state started at its guess" not in counts
    shared = sorted(set(window) & set(whole))
    assert len(shared) > 0.95 * len(whole)
    moved = np.array([np.linalg.norm(window[k][:2] - whole[k][:2]) for k in shared])
    # measured: median 0.014 m, p90 0.028 m, max 0.065 m
    assert np.median(moved) < 0.03 and np.percentile(moved, 90) < 0.06


def test_a_range_to_a_node_never_seen_makes_a_new_node_and_reports_why() -> None:
    anchors = anchors_square()
    records = [*anchors, *static_ranges("n1", (8.0, 9.0, 1.5), anchors, np.arange(0, 6, 0.2))]
    records.append(Range(6.0, "n1", "stranger", 5.0, 0.1))
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    for rnd in iter_rounds(records, 1 / 6):
        tracker.update(rnd)
    status = {s.node_id: s for s in tracker.status()}
    assert status["n1"].state == "tracking"
    assert status["stranger"].state == "pending"
    assert "not localisable" in status["stranger"].reason


def test_a_node_with_too_few_measurements_is_reported_and_the_rest_go_on() -> None:
    anchors = anchors_square()
    records = [*anchors, *static_ranges("good", (8.0, 9.0, 1.5), anchors, np.arange(0, 6, 0.2))]
    records += static_ranges("sparse", (12.0, 4.0, 1.5), anchors[:2], np.array([1.0, 3.0]))
    records.sort(key=lambda r: getattr(r, "t", -1.0))
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    estimates = [e for rnd in iter_rounds(records, 1 / 6) for e in tracker.update(rnd).estimates]
    status = {s.node_id: s for s in tracker.status()}
    assert status["sparse"].state == "pending" and "ranges" in status["sparse"].reason
    good = [e for e in estimates if e.id == "good"]
    assert good and np.linalg.norm(np.subtract(good[-1].xyz[:2], (8.0, 9.0))) < 0.3


def test_records_out_of_order_within_the_window_are_used() -> None:
    anchors = anchors_square()
    records = [*anchors, *static_ranges("n", (8.0, 9.0, 1.5), anchors, np.arange(0, 8, 0.2))]
    timed = [r for r in records if isinstance(r, Range)]
    late = timed[::7]
    shuffled = [*anchors, *[r for r in timed if r not in late]]
    for rec in late:  # each arrives about half a second after its time
        i = next(
            (k for k, r in enumerate(shuffled) if getattr(r, "t", -1) > rec.t + 0.5),
            len(shuffled),
        )
        shuffled.insert(i, rec)
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    for rnd in iter_rounds(shuffled, 1 / 6):
        tracker.update(rnd)
    counts = tracker.frontend.counts
    assert counts["used: range"] + counts["buffered: range"] >= 0.95 * len(timed)
    assert not any("older than the window" in k for k in counts)


def test_a_log_without_anchors_is_a_clear_error() -> None:
    records = static_ranges("n", (1.0, 2.0, 0.0), anchors_square(), np.arange(0, 2, 0.5))
    with pytest.raises(NoAnchorsError, match="anchor"):
        require_reference(records)
    with pytest.raises(NoAnchorsError):
        run_online(records, load_config(), ReadReport())


def test_a_solver_failure_rebuilds_the_window_and_tracking_goes_on() -> None:
    """GTSAM raising (an indeterminate system) costs one rebuild with QR, not the run; two
    lags later the window is back on Cholesky (QR is slower and its heap churn stays)."""
    sim = simulated_testbed(seed=3, duration_s=DURATION_S)
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    rounds = list(iter_rounds(sim.records, 1 / 6))
    for rnd in rounds[:60]:
        tracker.update(rnd)

    class FailsOnce:
        """The smoother, except that its next update stores the data and then raises."""

        def __init__(self, inner: object) -> None:
            self.inner = inner

        def __getattr__(self, name: str) -> object:
            return getattr(self.inner, name)

        def update(self, *args: object) -> None:
            tracker.backend.smoother = self.inner
            self.inner.update(*args)  # type: ignore[attr-defined]
            raise RuntimeError("Indeterminate linear system detected near variable v1")

    tracker.backend.smoother = FailsOnce(tracker.backend.smoother)  # type: ignore[assignment]
    estimates = [e for rnd in rounds[60:] for e in tracker.update(rnd).estimates]
    assert tracker.backend.recoveries == 1
    assert tracker.backend.factorization == "CHOLESKY" and tracker.backend.rebuilds == 2
    res = evaluate(estimates, sim.truth, (10.0, DURATION_S)).by_group()
    assert res["uav"].h_median < 0.6 and res["hop1-static"].h_median < 1.5


def _shifted_by(records: list, shift_s: float) -> list:
    """Every time in the records moved by `shift_s` (odometry's start time too)."""
    out = []
    for r in records:
        if getattr(r, "t", None) is None:
            out.append(r)
            continue
        change = {"t": r.t + shift_s}
        if getattr(r, "t0", None) is not None:
            change["t0"] = r.t0 + shift_s
        out.append(replace(r, **change))
    return out


@pytest.mark.parametrize("shift_s", [1.7e9])
def test_a_log_shifted_in_time_gives_the_same_estimates_shifted(shift_s: float) -> None:
    """No decision may depend on the clock's origin (a Unix-time log, a logger's uptime).
    Here the shift is not exact (the times are rounded on the way); exact shifts of every
    size, on every engine, are tests/test_determinism.py's."""
    sim = simulated_testbed(seed=1, duration_s=20.0)
    base = _shifted_by(list(sim.records), 5.0)  # t = 0 itself is not special either
    cfg = load_config()
    a = run_online(base, cfg, ReadReport(), keep_estimates=True).estimates
    b = run_online(_shifted_by(base, shift_s), cfg, ReadReport(), keep_estimates=True).estimates
    assert len(a) == len(b) > 500
    # a 1.7e9 s clock resolves 0.24 us: positions agree to what that moves a 5 m/s UAV
    tol_m = 1e-6 if shift_s < 1e6 else 1e-3
    for x, y in zip(a, b, strict=True):
        assert x.id == y.id and abs(y.t - shift_s - x.t) < 1e-5
        assert np.linalg.norm(np.subtract(x.xyz, y.xyz)) < tol_m


def test_interpolated_ranges_are_weighed_again_at_the_current_estimate(online_run) -> None:  # type: ignore[no-untyped-def]
    _, tracker, _ = online_run
    counts = tracker.frontend.counts
    # by the Huber kernel (interpolated ranges) or, when on, the NLOS mixture (every range)
    reweighed = (
        counts["re-weighed: range (NLOS mixture)"] + counts["re-weighed: interpolated range"]
    )
    assert reweighed > 0
    # only a minority moves by more than a factor of two: the rest keep their factor
    ranges = counts["used: range"] + counts["deferred: range (waits for the next keyframe)"]
    assert reweighed < 0.2 * ranges  # measured 2.8 % (Huber), 6.6 % (the mixture)


def test_joint_marginals_equal_the_solver_s_own(online_run) -> None:  # type: ignore[no-untyped-def]
    _, tracker, _ = online_run
    keys = [c.newest.key_p for c in tracker.builder.chains.values()]
    joint = tracker.backend.joint_covariances(keys)
    single = tracker.backend.covariances(keys)
    for k in keys:
        np.testing.assert_allclose(joint[k], single[k], rtol=1e-6, atol=1e-9)


def test_a_round_that_reorders_the_tree_leaves_its_marginals_to_the_next() -> None:
    sim = simulated_testbed(seed=3, duration_s=20.0)
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    calls: list[int] = []
    single = tracker.backend.covariances
    tracker.backend.covariances = lambda keys: calls.append(len(keys)) or single(keys)  # type: ignore[method-assign]
    deferred, in_a_row, longest = 0, 0, 0
    rounds = []
    for r in iter_rounds(sim.records, 1 / 6):
        before = len(calls)
        rounds.append(tracker.update(r))
        if tracker.backend.tree_rebuilt and len(calls) == before:
            deferred, in_a_row = deferred + 1, in_a_row + 1
        else:
            in_a_row = 0
        longest = max(longest, in_a_row)
    assert deferred > 10 and longest <= 2  # measured: marginalisation and relinearisation
    late = [e for r in rounds[30:] for e in r.estimates]
    assert late and all(e.cov is not None for e in late)


def test_a_policy_plugs_into_both_solvers() -> None:
    """Another system's rules enter through the policy factory; both solvers run them."""
    from fgloc.estimator.frontend import Frontend

    seen: list[str] = []

    class Counting(Frontend):
        def ingest(self, record) -> None:  # type: ignore[no-untyped-def]
            seen.append(type(record).__name__)
            super().ingest(record)

    sim = simulated_testbed(seed=3, duration_s=10.0)
    tracker = OnlineTracker(load_config(), policy=Counting, plugins=SYSTEMS)
    for r in iter_rounds(sim.records, 1 / 6):
        tracker.update(r)
    online_seen = len(seen)
    BatchSmoother(load_config(), policy=Counting, plugins=SYSTEMS).smooth(sim.records)
    # every record at least once each (a node's buffered ranges go in again when it enters)
    assert online_seen >= len(sim.records) and len(seen) - online_seen >= len(sim.records)


def test_the_systems_plug_into_the_estimator_which_knows_none() -> None:
    """Without plug-ins the frontend uses no system's own records (a TrackIO region is
    counted unused); with them the region is TrackIO's, and a plug-in's hooks are called at
    their points (ranges to anchors, every timed record)."""
    from fgloc.core.records import Region
    from fgloc.estimator.policy import Plugin

    calls: list[str] = []

    class Spy(Plugin):
        def __init__(self, config, host) -> None:  # type: ignore[no-untyped-def]
            self.host = host

        def observe_time(self, t: float) -> None:
            calls.append("time")

        def heard_anchor(self, node_id: str, t: float) -> None:
            calls.append("anchor")

    anchors = anchors_square()
    region = Region(((0.0, 0.0), (20.0, 0.0), (20.0, 20.0)), inside=True, id="hall")
    records = [
        *anchors,
        region,
        *static_ranges("n1", (8.0, 9.0, 1.5), anchors, np.arange(0, 3, 0.2)),
    ]
    bare = OnlineTracker(load_config(), plugins=(Spy,))
    with_systems = OnlineTracker(load_config(), plugins=SYSTEMS)
    for rnd in iter_rounds(records, 1 / 6):
        bare.update(rnd)
        with_systems.update(rnd)
    assert bare.counts()["unused: region records"] == 1
    assert with_systems.counts()["used: region"] == 1
    timed = sum(1 for r in records if getattr(r, "t", None) is not None)
    # a node's buffered ranges go in again when it enters
    assert calls.count("time") >= timed and calls.count("anchor") >= timed
    assert {s.node_id: s.state for s in bare.status()}["n1"] == "tracking"


def test_a_gated_range_comes_back_with_its_round_not_in_a_list_of_the_frontend() -> None:
    """A range the innovation gate drops is an event of its round (`RoundEvents.outliers`,
    in the round's residuals flagged "outlier"); the frontend keeps no list for callers."""
    anchors = anchors_square()
    records = [*anchors, *static_ranges("n1", (8.0, 9.0, 1.5), anchors, np.arange(0, 8, 0.2))]
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    for rnd in iter_rounds(records, 1 / 6):
        tracker.update(rnd)
    far = Range(8.1, "n1", anchors[0].id, 80.0, 0.1)
    result = tracker.update([far])
    assert [r.flag for r in result.residuals if r.range_m == 80.0] == ["outlier"]
    assert tracker.update([]).residuals == []  # the next round starts afresh
    assert not hasattr(tracker.frontend, "round_outliers")


def test_an_indeterminate_estimate_after_an_update_is_no_crash() -> None:
    """A UAV ranged once to an anchor and twice to a node that is not one, beside one fix:
    iSAM2's update goes through, its back-substitution meets an indeterminate system (found
    by a probe of `import rosbag`: a traceback from `track`). The estimate is then the
    linearisation point, and the run goes on."""
    from fgloc.core.records import Anchor, Fix

    records = [
        Anchor("beacon1", (0.0, 0.0, 0.0)),
        Range(1000.0, "uav", "beacon2", 6.0, 0.1),
        Fix(1000.32, "uav", (0.0, 0.0, 0.0), (2.0, 2.0, 3.0)),
        Range(1000.4, "uav", "beacon1", 5.02, 0.1),
        Range(1001.8, "uav", "beacon2", 6.09, 0.1),
    ]
    summary = run_online(records, load_config(), ReadReport(), keep_estimates=True)
    assert summary.estimates and all(e.id == "uav" for e in summary.estimates)
