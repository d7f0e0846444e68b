"""Many node IDs (issue 22): a short testbed log with thousands of unknown IDs added. The
real nodes still enter and track about as well as without them, the junk waits, the warning
names the count, and entry attempts put off by the per-round budget are counted."""

from __future__ import annotations

import random
from functools import lru_cache
from pathlib import Path

import pytest

from fgloc.core.config import load_config
from fgloc.core.records import Range, Record, record_time
from fgloc.estimator.lifecycle import PUT_OFF
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import RunSummary, run_batch, run_online
from fgloc.sim.trackio import SimOutput
from tests.helpers import simulated_testbed

REAL = {"uav", "s1", "s2", "s3", "w1", "w2", "w3", "m1", "d1", "d2"}


@lru_cache(maxsize=1)
def _testbed() -> SimOutput:
    return simulated_testbed(seed=1, duration_s=8.0)


def _with_junk(n_ids: int, ranges_each: int) -> list[Record]:
    """The testbed's records and `n_ids` unknown IDs spread over the log, each heard in
    `ranges_each` ranges (random lengths) from the beacons, in time order. They take the
    times of the testbed's own ranges, so the rounds are cut where they were."""
    sim = _testbed()
    times = sorted({r.t for r in sim.records if isinstance(r, Range)})
    rng = random.Random(1)
    junk: list[Record] = []
    for i in range(n_ids):
        t = times[(i * len(times)) // n_ids]
        for k in range(ranges_each):
            beacon = f"beacon{k % 4 + 1}"
            junk.append(Range(t, beacon, f"junk{i:05d}", rng.uniform(1, 30), 0.1))
    untimed = [r for r in sim.records if record_time(r) is None]
    timed = [r for r in sim.records if record_time(r) is not None] + junk
    return untimed + sorted(timed, key=lambda r: record_time(r) or 0.0)


def _errors(summary: RunSummary) -> dict[str, float]:
    ests = [e for e in summary.estimates if e.id in REAL]
    return {c.group: c.h_median for c in evaluate(ests, _testbed().truth).classes if c.estimates}


def _track(records: list[Record]) -> RunSummary:
    return run_online(records, load_config(), ReadReport(), keep_estimates=True)


def _tracking(summary: RunSummary) -> set[str]:
    return {s.node_id for s in summary.status if s.state == "tracking"}


def test_ten_thousand_ids_heard_once_leave_the_real_nodes_tracking_and_are_warned() -> None:
    clean = _errors(_track(list(_testbed().records)))
    summary = _track(_with_junk(10_000, 1))
    assert _tracking(summary) >= REAL
    pending = [w for w in summary.warnings if "nodes pending" in w]
    assert pending and pending[0].startswith("10,000 nodes pending")
    # measured (the same at c07515a: not the entry budget's doing, it never binds here):
    # hop1-static 0.75 m against 0.49 m clean, hop2-static 0.81 against 0.58, uav 0.38 both.
    # Since issue 24 (the marginalisation grid counted from its origin): hop2-static 1.30
    # against 0.60. The junk moves each round's latest time, and with it the marginalisation
    # cut (the cut should follow the round's grid time, not its latest record: left open)
    for group, error in _errors(summary).items():
        assert error < clean[group] + 0.8, (group, error, clean[group])


def test_junk_ids_that_could_be_solved_do_not_starve_the_real_nodes() -> None:
    """1,000 IDs of four random ranges each: each is worth a solve, more wait than one
    solve a round reaches, so the real nodes (tens of ranges each) go first."""
    summary = _track(_with_junk(1_000, 4))
    assert _tracking(summary) >= REAL  # before: 8 of 9 real nodes stayed pending
    assert summary.counts[PUT_OFF] > 1_000
    assert any(w.startswith("1,000 nodes pending") for w in summary.warnings)


def test_smooth_with_ids_heard_once_smooths_the_real_nodes_and_warns() -> None:
    summary = run_batch(_with_junk(1_000, 1), load_config(), ReadReport(), progress=False)
    assert _tracking(summary) >= REAL
    assert any(w.startswith("1,000 nodes pending") for w in summary.warnings)


def test_smooth_solves_few_entries_a_round_when_junk_ids_crowd_in() -> None:
    """1,000 IDs of four random ranges each: the smoother (no budget of its own) tries at
    most `OVERLOADED_SOLVES` entries a round, the real nodes first (at c07515a every one
    was solved every retry: `smooth` took 148 s instead of 4 s; now 7 s)."""
    summary = run_batch(_with_junk(1_000, 4), load_config(), ReadReport(), progress=False)
    assert _tracking(summary) >= REAL
    assert summary.counts[PUT_OFF] > 1_000
    assert summary.counts["entry rounds with more nodes waiting than the budget reaches"] > 0


def test_a_runs_summary_names_a_few_waiting_nodes_not_ten_thousand(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from fgloc.cli.common import REPORT_NODES, report_run
    from fgloc.core.results import NodeStatus

    summary = RunSummary(ReadReport(source="x"))
    summary.status = [
        NodeStatus(f"junk{i}", "pending", "no measurement yet") for i in range(10_000)
    ]
    report_run(summary, tmp_path)
    lines = capsys.readouterr().out.splitlines()
    assert sum("junk" in line for line in lines) == REPORT_NODES
    assert any("and 9,980 more not tracking" in line for line in lines)
