"""`fgloc bench floors`: floor finding (TrackIO §3.5) on the simulated multi-floor building
(`fgloc.sim.sweep`), per radio profile, seeds pooled.

After one sweep: the share of nodes whose floor is correct, wrong and undetermined (of all
nodes, and of the nodes the UAV reached in the sweep), the height error of the nodes with a
floor (median, p90) and the share of them whose true height is inside the fit's 95 %
interval; and the floors once the nodes out of the UAV's reach have been fitted through the
found ones (`fgloc.systems.trackio.multihop`, from the tracking with the found heights). Then
tracking on, online, from `SETTLE_S` after the sweep: horizontal and vertical
error of the indoor nodes (those whose floor was found, and the others), with the found
heights as `altitude` records and with none (full 3-D); `--reference` adds the true floors'
heights (sigma `REFERENCE_SIGMA_M`). A second table
runs the sweep short of the top floor: that floor's nodes must come out undetermined, the
others as before.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Estimate, Record
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import truth_tracks
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.sweep import CARRY_M, SweepOutput, SweepScenario, simulate_sweep
from fgloc.systems.trackio.floors import (
    Building,
    FloorFinder,
    FloorReport,
    heights_from,
    with_heights,
)
from fgloc.systems.trackio.multihop import SETTLE_S as HOP_SETTLE_S
from fgloc.systems.trackio.multihop import WINDOW_S as HOP_WINDOW_S
from fgloc.systems.trackio.multihop import multihop_floors

SETTLE_S = 5.0  # tracking errors count from this long after the sweep
REFERENCE_SIGMA_M = 0.3
TUNED_ON = "typical seeds 1-3 (the sweep's climb, bob and the walker's q)"
METHODS = ("found heights", "no heights (3-D)", "true heights")


@dataclass
class FloorRow:
    radio: str
    nodes: int = 0
    reached: int = 0
    correct: int = 0
    wrong: int = 0
    undetermined: int = 0
    correct_reached: int = 0
    hop_correct: int = 0  # after the multi-hop pass
    hop_wrong: int = 0
    z_err_m: list[float] = field(default_factory=list)
    z_inside: list[bool] = field(default_factory=list)
    horizontal_m: dict[str, list[float]] = field(default_factory=dict)
    vertical_m: dict[str, list[float]] = field(default_factory=dict)


def floors_bench(
    seeds: Sequence[int],
    radios: Sequence[str],
    track_s: float,
    floors: int = 3,
    reference: bool = False,
    config: EstimatorConfig | None = None,
) -> list[FloorRow]:
    """One row per radio profile, seeds pooled."""
    config = config or EstimatorConfig()
    rows = []
    for radio in radios:
        row = FloorRow(radio)
        for seed in seeds:
            _seed(row, seed, radio, floors, track_s, reference, config)
        rows.append(row)
    return rows


def _scenario(seed: int, radio: str, floors: int, track_s: float, **kw: object) -> SweepScenario:
    sweep = SweepScenario.model_validate(dict(seed=seed, radio=radio, floors=floors, **kw))
    return sweep.model_copy(update={"duration_s": sweep.sweep_end_s() + 0.5 + track_s})


def _seed(
    row: FloorRow,
    seed: int,
    radio: str,
    floors: int,
    track_s: float,
    reference: bool,
    config: EstimatorConfig,
) -> None:
    sim = simulate_sweep(_scenario(seed, radio, floors, track_s))
    report = FloorFinder(Building(tuple(sim.floor_z_m)), config).find(sim.records)
    _score_floors(row, sim, report)
    t_end = sim.scenario.t0_s + sim.scenario.duration_s
    sweep_end = report.sweep_t[1]
    inputs: dict[str, Iterable[Record]] = {
        METHODS[0]: with_heights(sim.records, heights_from(report, sweep_end, t_end, config)),
        METHODS[1]: sim.records,
    }
    if reference:
        inputs[METHODS[2]] = with_heights(sim.records, _true_heights(sim, report.sweep_t[1]))
    tracks = truth_tracks(sim.truth)
    found = {n for n, v in report.nodes.items() if v.floor is not None}
    for method, records in inputs.items():
        ests = _track(records, config)
        if method == METHODS[0]:
            _score_multihop(row, sim, multihop_floors(report, sim.records, ests, config))
        ests = [e for e in ests if e.id in sim.floor_of and e.t >= sweep_end + SETTLE_S]
        for subset, keep in (("floor found", True), ("undetermined", False)):
            h, v = _errors([e for e in ests if (e.id in found) == keep], tracks)
            row.horizontal_m.setdefault(f"{method} | {subset}", []).extend(h)
            row.vertical_m.setdefault(f"{method} | {subset}", []).extend(v)


def _score_floors(row: FloorRow, sim: SweepOutput, report: FloorReport) -> None:
    for node_id, true_floor in sim.floor_of.items():
        node = report.nodes.get(node_id)
        row.nodes += 1
        reached = node is not None and node.fit is not None
        row.reached += int(reached)
        if node is None or node.floor is None:
            row.undetermined += 1
            continue
        ok = node.floor == true_floor
        row.correct += int(ok)
        row.wrong += int(not ok)
        row.correct_reached += int(ok and reached)
        assert node.z_m is not None and node.sigma_z_m is not None
        err = node.z_m - (sim.floor_z_m[true_floor] + CARRY_M)
        row.z_err_m.append(abs(err))
        row.z_inside.append(abs(err) <= 1.96 * node.sigma_z_m)


def _score_multihop(row: FloorRow, sim: SweepOutput, report: FloorReport) -> None:
    for node_id, true_floor in sim.floor_of.items():
        node = report.nodes.get(node_id)
        if node is not None and node.floor is not None:
            row.hop_correct += int(node.floor == true_floor)
            row.hop_wrong += int(node.floor != true_floor)


def _true_heights(sim: SweepOutput, t_from: float) -> list[Altitude]:
    t_end = sim.scenario.t0_s + sim.scenario.duration_s
    return [
        Altitude(float(t), node_id, sim.floor_z_m[k] + CARRY_M, REFERENCE_SIGMA_M)
        for node_id, k in sim.floor_of.items()
        for t in np.arange(t_from, t_end, 1.0)
    ]


def _track(records: Iterable[Record], config: EstimatorConfig) -> list[Estimate]:
    tracker = OnlineTracker(config, plugins=SYSTEMS)
    out: list[Estimate] = []
    for rnd in iter_rounds(records, config.online.round_period_s):
        out += tracker.update(rnd).estimates
    return out


def _errors(ests: list[Estimate], tracks) -> tuple[list[float], list[float]]:  # type: ignore[no-untyped-def]
    h: list[float] = []
    v: list[float] = []
    for node_id in sorted({e.id for e in ests}):
        mine = [e for e in ests if e.id == node_id]
        truth = tracks[node_id].at(np.array([e.t for e in mine]))
        xyz = np.array([e.xyz for e in mine])
        h += list(np.linalg.norm(xyz[:, :2] - truth[:, :2], axis=1))
        v += list(np.abs(xyz[:, 2] - truth[:, 2]))
    return h, v


@dataclass
class MissedRow:
    seed: int
    missed_nodes: int
    missed_undetermined: int
    missed_wrong: int
    other_nodes: int
    other_correct: int
    other_wrong: int
    reasons: list[str]


def missed_floor_bench(
    seeds: Sequence[int], radio: str, floors: int = 3, config: EstimatorConfig | None = None
) -> list[MissedRow]:
    """The sweep reaches all floors but the top one: per seed, how its nodes and the others
    come out (floor finding only)."""
    config = config or EstimatorConfig()
    out = []
    for seed in seeds:
        sc = _scenario(seed, radio, floors, 0.0, sweep_floors=floors - 1)
        sim = simulate_sweep(sc)
        report = FloorFinder(Building(tuple(sim.floor_z_m)), config).find(sim.records)
        top = floors - 1
        mine = [n for n, k in sim.floor_of.items() if k == top]
        rest = [n for n, k in sim.floor_of.items() if k != top]
        floor = {n: report.nodes[n].floor if n in report.nodes else None for n in sim.floor_of}
        out.append(
            MissedRow(
                seed,
                len(mine),
                sum(floor[n] is None for n in mine),
                sum(floor[n] is not None for n in mine),
                len(rest),
                sum(floor[n] == sim.floor_of[n] for n in rest),
                sum(floor[n] is not None and floor[n] != sim.floor_of[n] for n in rest),
                sorted({report.nodes[n].reason.split(":")[0] for n in mine if n in report.nodes}),
            )
        )
    return out


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.0f} %" if b else "-"


def _med_p90(x: Sequence[float]) -> str:
    if not len(x):
        return "-"
    return f"{np.median(x):.2f} / {np.percentile(x, 90):.2f}"


def format_floors(rows: list[FloorRow], seeds: Sequence[int], track_s: float) -> str:
    out = [
        f"Floor finding after one sweep, seeds {seeds[0]}-{seeds[-1]} pooled (tuned on "
        f"{TUNED_ON}); tracking errors (m) online from {SETTLE_S:.0f} s after the sweep "
        f"for {track_s:.0f} s",
        "| profile | nodes | correct | wrong | undetermined | correct of reached "
        f"| height err med / p90 m | in 95 % | + multi-hop ({HOP_SETTLE_S + HOP_WINDOW_S:.0f} s "
        "later): correct / wrong |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.radio} | {r.nodes} | {_pct(r.correct, r.nodes)} | {_pct(r.wrong, r.nodes)} "
            f"| {_pct(r.undetermined, r.nodes)} | {_pct(r.correct_reached, r.reached)} "
            f"({r.reached} reached) | {_med_p90(r.z_err_m)} "
            f"| {_pct(sum(r.z_inside), len(r.z_inside))} "
            f"| {_pct(r.hop_correct, r.nodes)} / {_pct(r.hop_wrong, r.nodes)} |"
        )
    out += [
        "",
        "| profile | tracking with | nodes | horizontal med / p90 m | vertical med / p90 m |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        for method in r.horizontal_m:
            out.append(
                f"| {r.radio} | {method} | {_med_p90(r.horizontal_m[method])} "
                f"| {_med_p90(r.vertical_m[method])} |"
            )
    return "\n".join(out)


def format_missed(rows: list[MissedRow], radio: str) -> str:
    out = [
        f"A sweep short of the top floor ({radio}): its nodes and the others",
        "| seed | top floor: undetermined / wrong of | other floors: correct / wrong of "
        "| why undetermined |",
        "|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.seed} | {r.missed_undetermined} / {r.missed_wrong} of {r.missed_nodes} "
            f"| {r.other_correct} / {r.other_wrong} of {r.other_nodes} | {'; '.join(r.reasons)} |"
        )
    return "\n".join(out)
