"""`fgloc bench multihop`: TrackIO's multi-hop tracking (§3.2) and several UAVs on the
simulated testbed, with the concurrent protocol's rounds.

Per radio profile, seeds pooled, online (`fgloc track`'s pipeline, hops written with the
estimates):

- `hops`: the testbed with hop3 nodes in the annex (2 static, 1 walking), one UAV: the
  horizontal median per class, and how often each estimate's hop equals the simulator's
  true hop of that round;
- `two uavs`: the same nodes with a second UAV on the east face;
- `re-fix`: walking hop1 nodes in the `AFTER_S` after their true turns, with the hop2 and
  hop3 nodes' ranges to them and without (the spatial aperture of hop2 nodes, Fig. 11).
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.bench.harness import Col, table
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Range, Record
from fgloc.eval.metrics import evaluate, truth_tracks
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import run_online
from fgloc.sim.trackio import SimOutput, TrackioScenario, simulate_trackio
from fgloc.sim.turns import turn_times

CLASSES = {
    "hop1 static": ("hop1-static",),
    "hop1 walking": ("hop1-walking",),
    "hop2": ("hop2-static", "hop2-walking"),
    "hop3": ("hop3-static", "hop3-walking"),
    "uav": ("uav",),
}
AFTER_S = 5.0
HOP3 = {"n_hop3_static": 2, "n_hop3_walking": 1}


@dataclass
class Row:
    radio: str
    setup: str
    errors: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    hop_right: int = 0
    hop_total: int = 0
    hop_changes: int = 0
    false_changes: int = 0  # of the estimates' hop, where the simulator's did not change
    true_changes: int = 0  # of the simulator's hop, between a node's estimates
    node_minutes: float = 0.0


def multihop_bench(
    seeds: Sequence[int], duration_s: float, radios: Sequence[str], config: EstimatorConfig
) -> list[Row]:
    rows = []
    for radio in radios:
        by_setup = {s: Row(radio, s) for s in ("hops", "two uavs", "re-fix on", "re-fix off")}
        for seed in seeds:
            base = dict(seed=seed, duration_s=duration_s, radio=radio, **HOP3)
            sim = simulate_trackio(TrackioScenario.model_validate(base))
            _score(by_setup["hops"], sim, list(sim.records), config)
            two = simulate_trackio(TrackioScenario.model_validate(base | {"uavs": 2}))
            _score(by_setup["two uavs"], two, list(two.records), config)
            _refix(by_setup["re-fix on"], sim, list(sim.records), config)
            _refix(by_setup["re-fix off"], sim, _without_downstream(sim), config)
        rows += list(by_setup.values())
    return rows


def _run(records: list[Record], config: EstimatorConfig) -> tuple[list[Estimate], int]:
    summary = run_online(records, config, ReadReport(), keep_estimates=True)
    return summary.estimates, sum(s.hop_changes for s in summary.status)


def _score(row: Row, sim: SimOutput, records: list[Record], config: EstimatorConfig) -> None:
    estimates, changes = _run(records, config)
    by_group = evaluate(estimates, sim.truth).errors_h
    for name, groups in CLASSES.items():
        for g in groups:
            row.errors[name] += list(by_group.get(g, []))
    right, total = _hop_agreement(estimates, sim.hops)
    row.hop_right += right
    row.hop_total += total
    row.hop_changes += changes
    false, true = _false_changes(estimates, sim.hops)
    row.false_changes += false
    row.true_changes += true
    indoor = sum(1 for n in sim.nodes if n.group != "uav")
    row.node_minutes += indoor * sim.scenario.duration_s / 60.0


def _true_hop(
    t: float,
    node: str,
    starts: dict[str, list[float]],
    true_hops: dict[str, list[tuple[float, dict[str, int]]]],
) -> int | None:
    """The node's true hop at `t`: the smallest over the UAVs of its hop in their round."""
    hops = []
    for uav, rounds in true_hops.items():
        k = bisect.bisect_right(starts[uav], t) - 1
        if k >= 0 and node in rounds[k][1]:
            hops.append(rounds[k][1][node])
    return min(hops) if hops else None


def _false_changes(
    estimates: Sequence[Estimate], true_hops: dict[str, list[tuple[float, dict[str, int]]]]
) -> tuple[int, int]:
    """Between each node's consecutive estimates: how often the written hop changed while
    the true hop did not (false), and how often the true hop changed (true)."""
    starts = {uav: [t for t, _ in rounds] for uav, rounds in true_hops.items()}
    by_node: dict[str, list[Estimate]] = defaultdict(list)
    for e in estimates:
        if e.extra.get("hop", 0) != 0:
            by_node[e.id].append(e)
    false = true = 0
    for node, rows in by_node.items():
        rows.sort(key=lambda e: e.t)
        truth = [_true_hop(e.t, node, starts, true_hops) for e in rows]
        for k in range(1, len(rows)):
            if truth[k] is None or truth[k - 1] is None:
                continue
            if truth[k] != truth[k - 1]:
                true += 1
            elif rows[k].extra["hop"] != rows[k - 1].extra["hop"]:
                false += 1
    return false, true


def _hop_agreement(
    estimates: Sequence[Estimate], true_hops: dict[str, list[tuple[float, dict[str, int]]]]
) -> tuple[int, int]:
    """Estimates whose `hop` equals the node's true hop: the smallest over the UAVs of its
    hop in each UAV's round the estimate falls in (nodes with a true hop then only)."""
    starts = {uav: [t for t, _ in rounds] for uav, rounds in true_hops.items()}
    right = total = 0
    for e in estimates:
        if e.extra.get("hop", 0) == 0:
            continue
        hops = []
        for uav, rounds in true_hops.items():
            k = bisect.bisect_right(starts[uav], e.t) - 1
            if k >= 0 and e.id in rounds[k][1]:
                hops.append(rounds[k][1][e.id])
        if hops:
            total += 1
            right += int(e.extra["hop"] == min(hops))
    return right, total


def _refix(row: Row, sim: SimOutput, records: list[Record], config: EstimatorConfig) -> None:
    walkers = {n.id for n in sim.nodes if n.group == "hop1-walking"}
    truth = [t for t in sim.truth if t.id in walkers]
    turns, tracks = turn_times(truth), truth_tracks(truth)
    estimates, _ = _run(records, config)
    for node in walkers:
        mine = [e for e in estimates if e.id == node]
        if not mine:
            continue
        times = np.array([e.t for e in mine])
        xy = np.array([e.xyz[:2] for e in mine])
        err = np.linalg.norm(xy - tracks[node].at(times)[:, :2], axis=1)
        near = np.zeros(len(mine), dtype=bool)
        for t in turns.get(node, []):
            near |= (times >= t) & (times <= t + AFTER_S)
        row.errors["hop1 walking"] += list(err[near])


def _without_downstream(sim: SimOutput) -> list[Record]:
    """The log without the ranges between walking hop1 nodes and hop2 or hop3 nodes."""
    group = {n.id: n.group for n in sim.nodes}
    walkers = {n for n, g in group.items() if g == "hop1-walking"}
    downstream = {n for n, g in group.items() if g.startswith(("hop2", "hop3"))}

    def keep(r: Record) -> bool:
        if not isinstance(r, Range):
            return True
        ends = {r.a, r.b}
        return not (ends & walkers and ends & downstream)

    return [r for r in sim.records if keep(r)]


def format_multihop(rows: list[Row], seeds: Sequence[int], duration_s: float) -> str:
    columns = [Col("radio", 9, align="<"), Col("setup", 12, align="<")]
    columns += [Col(c, 14, ".2f") for c in CLASSES]
    columns += [Col("hop right", 11, ".1%"), Col("changes/node-min", 18, ".2f")]
    columns += [Col("false/node-min", 16, ".2f"), Col("true/node-min", 15, ".2f")]
    lines = [
        [
            r.radio,
            r.setup,
            *(np.median(r.errors[c]) if r.errors.get(c) else None for c in CLASSES),
            r.hop_right / r.hop_total if r.hop_total else None,
            r.hop_changes / max(r.node_minutes, 1e-9) if r.hop_total else None,
            r.false_changes / max(r.node_minutes, 1e-9) if r.hop_total else None,
            r.true_changes / max(r.node_minutes, 1e-9) if r.hop_total else None,
        ]
        for r in rows
    ]
    title = (
        f"Multi-hop and several UAVs, protocol rounds, seeds {seeds[0]}-{seeds[-1]}, "
        f"{duration_s:.0f} s each, online: horizontal median (m) per class; the share of "
        "estimates whose hop is the round's true hop; hop changes per node-minute, and of "
        "those where the simulator's hop did not change (false); the simulator's own "
        "changes (true). re-fix: "
        f"walking hop1 nodes in the {AFTER_S:.0f} s after true turns, with (on) and without "
        "(off) the hop2/hop3 nodes' ranges to them"
    )
    return table(columns, lines, title=[title])
