"""`fgloc bench mirror`: the mirror ambiguity of the flight line on the simulated testbed.

Per radio profile and case — STRAIGHT flight with the building's `region` record, STRAIGHT
without, WAVY without — over seeds, the online tracker's indoor nodes: how many entered,
how many were ever estimated on the wrong side of the flight line (the principal line of the
UAV's true path; a node's side is that of its truth at the estimate's time), the hop1
nodes' horizontal median error and share inside their 95 % ellipse, and when the hop1
nodes entered (s from the log's start; a node still waiting counts as not entered). What
decided each entry with two hypotheses is counted (region, the chi-square test of the
ranges, the sequential test)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import TruthTrack, truth_tracks
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import UAV_ID, TrackioScenario, simulate_trackio
from fgloc.systems.trackio.mirror import principal_line

CASES = (("straight", True), ("straight", False), ("wavy", False))
IN95_CHI2_2DOF = 5.991


@dataclass
class MirrorRow:
    radio: str
    path: str
    region: bool
    nodes: int = 0
    entered: int = 0
    wrong_side: int = 0
    hop1_nodes: int = 0
    hop1_entered: int = 0
    hop1_err_m: list[float] = field(default_factory=list)
    hop1_in95: list[bool] = field(default_factory=list)
    hop1_entry_s: list[float] = field(default_factory=list)
    decided_by: Counter[str] = field(default_factory=Counter)


def mirror_bench(
    seeds: Sequence[int], duration_s: float, radios: Sequence[str], config: EstimatorConfig
) -> list[MirrorRow]:
    rows = []
    for radio in radios:
        for path, region in CASES:
            row = MirrorRow(radio, path, region)
            for seed in seeds:
                _seed(row, seed, duration_s, config)
            rows.append(row)
    return rows


def _seed(row: MirrorRow, seed: int, duration_s: float, config: EstimatorConfig) -> None:
    sc = TrackioScenario(
        seed=seed, duration_s=duration_s, radio=row.radio, uav_path=row.path, region=row.region
    )
    sim = simulate_trackio(sc)
    tracker = OnlineTracker(config, plugins=SYSTEMS)
    estimates: list[Estimate] = []
    for rnd in iter_rounds(sim.records, config.online.round_period_s):
        estimates += tracker.update(rnd).estimates
    tracks = truth_tracks(sim.truth)
    c0, normal = principal_line(tracks[UAV_ID].xyz)
    status = {s.node_id: s for s in tracker.status()}
    indoor = [n.id for n in sim.nodes if n.group != "uav"]
    for node_id in indoor:
        mine = [e for e in estimates if e.id == node_id]
        row.nodes += 1
        row.entered += bool(mine)
        row.wrong_side += _wrong_side(mine, tracks[node_id], c0, normal)
        mirror = status[node_id].mirror if node_id in status else None
        if mirror is not None and "decided_by" in mirror:
            row.decided_by[str(mirror["decided_by"])] += 1
        if tracks[node_id].group.startswith("hop1"):
            row.hop1_nodes += 1
            row.hop1_entered += bool(mine)
            if mine:
                row.hop1_entry_s.append(mine[0].t - sc.t0_s)
            _score(row, mine, tracks[node_id])


def _score(row: MirrorRow, estimates: list[Estimate], track: TruthTrack) -> None:
    """Horizontal errors of a node's estimates, and whether each lies in its 95 % ellipse."""
    for e in estimates:
        err = np.asarray(e.xyz[:2]) - track.at(np.array([e.t]))[0, :2]
        row.hop1_err_m.append(float(np.linalg.norm(err)))
        if e.cov is not None:
            cov = np.asarray(e.cov, float)[:2, :2]
            row.hop1_in95.append(float(err @ np.linalg.solve(cov, err)) <= IN95_CHI2_2DOF)


def _wrong_side(
    estimates: list[Estimate], track: TruthTrack, c0: np.ndarray, normal: np.ndarray
) -> bool:
    """Whether any estimate lies on the other side of the flight line than the truth."""
    if not estimates:
        return False
    times = np.array([e.t for e in estimates])
    est_side = (np.array([e.xyz[:2] for e in estimates]) - c0) @ normal
    true_side = (track.at(times)[:, :2] - c0) @ normal
    return bool(np.any(np.sign(est_side) != np.sign(true_side)))


def format_mirror(rows: list[MirrorRow], seeds: Sequence[int], duration_s: float) -> str:
    head = (
        f"{'radio':<9}{'case':<17}{'entered':>9}{'wrong side':>11}{'hop1 entered':>13}"
        f"{'hop1 h_med':>11}{'in95':>6}{'entry s p50/p90':>17}  decided by"
    )
    out = [
        f"Mirror ambiguity, seeds {seeds[0]}-{seeds[-1]}, {duration_s:.0f} s each: indoor nodes "
        "entered, nodes ever estimated on the wrong side of the flight line, hop1 nodes "
        "entered, their horizontal median error (m) and share in the 95 % ellipse, when they "
        "entered (s), what decided entries with two hypotheses",
        head,
        "-" * (len(head) + 30),
    ]
    for r in rows:
        case = f"{r.path} {'+ region' if r.region else 'no region'}"
        entry = r.hop1_entry_s
        when = f"{np.median(entry):.1f} / {np.percentile(entry, 90):.1f}" if entry else "-"
        err = f"{np.median(r.hop1_err_m):.2f}" if r.hop1_err_m else "-"
        in95 = f"{np.mean(r.hop1_in95):.0%}" if r.hop1_in95 else "-"
        decided = ", ".join(f"{k} {v}" for k, v in sorted(r.decided_by.items())) or "-"
        out.append(
            f"{r.radio:<9}{case:<17}{f'{r.entered}/{r.nodes}':>9}{r.wrong_side:>11}"
            f"{f'{r.hop1_entered}/{r.hop1_nodes}':>13}{err:>11}{in95:>6}{when:>17}  {decided}"
        )
    return "\n".join(out)
