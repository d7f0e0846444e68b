"""`fgloc bench turns`: turn detection (TrackIO §3.1.2) on the simulated testbed's walking
hop1 nodes, per seed and radio profile. A true turn (`fgloc.sim.turns`) is detected when
the online tracker flags the node within `EARLY_S` before to `LATE_S` after it; a flag
near no true turn is a false alarm. Error around turns: the horizontal error of the node's
online estimates in the `AFTER_S` after each true turn, with turn handling (the default)
and without (`motion.turn_detector: off`), in the same run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import truth_tracks
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.sim.turns import turn_times

EARLY_S = 1.0
LATE_S = 3.0
AFTER_S = 5.0
GROUP = "hop1-walking"


@dataclass
class TurnRow:
    radio: str
    true_turns: int = 0
    detected: int = 0
    false_alarms: int = 0
    innovation_flags: int = 0  # the innovation check beside the test (stale states)
    node_minutes: float = 0.0
    delay_s: list[float] = field(default_factory=list)
    around_on_m: list[float] = field(default_factory=list)
    around_off_m: list[float] = field(default_factory=list)
    walking_on_m: list[float] = field(default_factory=list)
    walking_off_m: list[float] = field(default_factory=list)


def turns_bench(
    seeds: Sequence[int], duration_s: float, radios: Sequence[str], config: EstimatorConfig
) -> list[TurnRow]:
    rows = []
    for radio in radios:
        row = TurnRow(radio)
        for seed in seeds:
            _seed(row, seed, duration_s, radio, config)
        rows.append(row)
    return rows


def _seed(row: TurnRow, seed: int, duration_s: float, radio: str, config: EstimatorConfig) -> None:
    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=radio))
    walkers = {t.id for t in sim.truth if t.group == GROUP}
    truth = [t for t in sim.truth if t.id in walkers]
    turns = turn_times(truth)
    tracks = truth_tracks(truth)
    on, turns_found, jumps = _run(sim.records, config)
    events = sorted(turns_found + jumps, key=lambda e: e[1])  # both flag a change of motion
    motion = config.motion.model_copy(update={"turn_detector": "off"})
    off, _, _ = _run(sim.records, config.model_copy(update={"motion": motion}))
    for node in sorted(walkers):
        flagged = [t for n, t in events if n == node]
        row.innovation_flags += sum(1 for n, _ in jumps if n == node)
        true = turns.get(node, [])
        row.true_turns += len(true)
        row.node_minutes += duration_s / 60.0
        for t in true:
            hits = [f for f in flagged if t - EARLY_S <= f <= t + LATE_S]
            if hits:
                row.detected += 1
                row.delay_s.append(min(hits) - t)
        row.false_alarms += sum(
            1 for f in flagged if not any(t - EARLY_S <= f <= t + LATE_S for t in true)
        )
        for ests, around, whole in (
            (on, row.around_on_m, row.walking_on_m),
            (off, row.around_off_m, row.walking_off_m),
        ):
            mine = [e for e in ests if e.id == node]
            err = _horizontal(mine, tracks[node])
            times = np.array([e.t for e in mine])
            near = np.zeros(len(mine), dtype=bool)
            for t in true:
                near |= (times >= t) & (times <= t + AFTER_S)
            around += list(err[near])
            whole += list(err)


def _run(records, config: EstimatorConfig):  # type: ignore[no-untyped-def]
    """The online estimates, the turns detected and the innovation jumps flagged."""
    tracker = OnlineTracker(config, plugins=SYSTEMS)
    estimates: list[Estimate] = []
    for rnd in iter_rounds(records, config.online.round_period_s):
        estimates += tracker.update(rnd).estimates
    frontend = tracker.frontend
    return estimates, list(frontend.turn_events), list(getattr(frontend, "maneuver_events", []))


def _horizontal(ests: list[Estimate], track) -> np.ndarray:  # type: ignore[no-untyped-def]
    if not ests:
        return np.zeros(0)
    times = np.array([e.t for e in ests])
    truth = track.at(times)
    xy = np.array([e.xyz[:2] for e in ests])
    return np.linalg.norm(xy - truth[:, :2], axis=1)


def format_turns(rows: list[TurnRow], seeds: Sequence[int], duration_s: float) -> str:
    head = (
        f"{'radio':<9}{'turns':>6}{'recall':>8}{'false/min':>10}{'delay s':>8}"
        f"{'around on':>10}{'around off':>11}{'walk on':>9}{'walk off':>9}{'jumps/min':>10}"
    )
    out = [
        f"Turn detection, walking hop1 nodes, seeds {seeds[0]}-{seeds[-1]}, {duration_s:.0f} s: "
        f"recall (a flag {EARLY_S:.0f} s before to {LATE_S:.0f} s after), false alarms per "
        f"node-minute, median delay; horizontal median error (m) in the {AFTER_S:.0f} s after "
        "turns and over the whole walk, with turn handling on and off. A flag is the likelihood-"
        "ratio test's or the innovation check's beside it (jumps: how many of the flags per "
        "node-minute were the check's)",
        head,
        "-" * len(head),
    ]
    for r in rows:
        med = lambda x: float(np.median(x)) if len(x) else float("nan")  # noqa: E731
        out.append(
            f"{r.radio:<9}{r.true_turns:>6}{r.detected / max(r.true_turns, 1):>8.0%}"
            f"{r.false_alarms / max(r.node_minutes, 1e-9):>10.2f}{med(r.delay_s):>8.2f}"
            f"{med(r.around_on_m):>10.2f}{med(r.around_off_m):>11.2f}"
            f"{med(r.walking_on_m):>9.2f}{med(r.walking_off_m):>9.2f}"
            f"{r.innovation_flags / max(r.node_minutes, 1e-9):>10.2f}"
        )
    return "\n".join(out)
