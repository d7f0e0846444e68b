"""`fgloc bench turns`: TrackIO's online decisions on the simulated testbed, per seed and radio
profile (a noise family and strength are part of the name: `typical+nlos-iid@2`).

The turn test (§3.1.2): a true turn (`fgloc.sim.turns`) of a walking hop1 node is detected
when the online tracker flags the node within `EARLY_S` before to `LATE_S` after it (recall);
a flag near no true turn is a false alarm, counted per node-minute apart on the static nodes
(every hop) and on the walking hop1 nodes (straight walking). Error: the horizontal median of
the online estimates per class (hop1 static, hop1 walking, hop2) with turn handling (the
configuration's) and without (`motion.turn_detector: off`), in the same run, and in the
`AFTER_S` after each true turn. The other decisions that fire online (entry, re-entry, retire,
mirror choice) are scored from the same run (`fgloc.bench.decisions`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.bench.decisions import LifecycleRow, format_lifecycle, score_lifecycle
from fgloc.bench.harness import Col, pooled, table, track_joint
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate
from fgloc.estimator.online import OnlineTracker
from fgloc.eval.metrics import truth_tracks
from fgloc.sim.trackio import SimOutput, TrackioScenario, simulate_trackio
from fgloc.sim.turns import turn_times

EARLY_S = 1.0
LATE_S = 3.0
AFTER_S = 5.0
GROUP = "hop1-walking"
CLASSES = {"static": ("hop1-static",), "walking": ("hop1-walking",), "hop2": ("hop2",)}


@dataclass
class TurnRow:
    radio: str
    true_turns: int = 0
    detected: int = 0
    false_alarms: int = 0  # walking hop1 nodes, flags near no true turn
    static_alarms: int = 0  # static nodes (every hop): every flag is false
    innovation_flags: int = 0  # the innovation check beside the test (stale states)
    node_minutes: float = 0.0
    static_minutes: float = 0.0
    delay_s: list[float] = field(default_factory=list)
    around_on_m: list[float] = field(default_factory=list)
    around_off_m: list[float] = field(default_factory=list)
    on_m: dict[str, list[float]] = field(default_factory=lambda: {c: [] for c in CLASSES})
    off_m: dict[str, list[float]] = field(default_factory=lambda: {c: [] for c in CLASSES})
    lifecycle: LifecycleRow = field(default_factory=LifecycleRow)


@dataclass(frozen=True)
class SeedRuns:
    """One simulated seed run twice online: with the configuration's turn handling, and off."""

    sim: SimOutput
    on: list[Estimate]
    off: list[Estimate]
    tracker: OnlineTracker  # the run with turn handling


def turns_bench(
    seeds: Sequence[int], duration_s: float, radios: Sequence[str], config: EstimatorConfig
) -> list[TurnRow]:
    def add(row: TurnRow, seed: int) -> None:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=row.radio))
        on, tracker = track_joint(sim.records, config)
        motion = config.motion.model_copy(update={"turn_detector": "off"})
        off, _ = track_joint(sim.records, config.model_copy(update={"motion": motion}))
        runs = SeedRuns(sim, on, off, tracker)
        score_turns(row, runs, duration_s)
        score_lifecycle(row.lifecycle, sim, on, tracker)

    return pooled(radios, seeds, TurnRow, add)


def score_turns(row: TurnRow, runs: SeedRuns, duration_s: float) -> None:
    """One seed's flags against its true turns, and its errors with the test on and off."""
    frontend = runs.tracker.frontend
    jumps = list(getattr(frontend, "maneuver_events", []))
    events = sorted([*frontend.turn_events, *jumps], key=lambda e: e[1])  # both flag motion
    groups = {t.id: t.group or "" for t in runs.sim.truth if t.group != "uav"}
    tracks = truth_tracks(t for t in runs.sim.truth if t.id in groups)
    turns = turn_times(t for t in runs.sim.truth if groups.get(t.id) == GROUP)
    for node in sorted(groups):
        flagged = [t for n, t in events if n == node]
        group = groups[node]
        if group.endswith("static"):
            row.static_alarms += len(flagged)
            row.static_minutes += duration_s / 60.0
        elif group == GROUP:
            row.innovation_flags += sum(1 for n, _ in jumps if n == node)
            _score_walker(row, flagged, turns.get(node, []), duration_s)
        cls = next((c for c, gs in CLASSES.items() if any(group.startswith(g) for g in gs)), None)
        true = turns.get(node, [])
        for ests, whole, around in ((runs.on, row.on_m, row.around_on_m),) + (
            (runs.off, row.off_m, row.around_off_m),
        ):
            mine = [e for e in ests if e.id == node]
            err = _horizontal(mine, tracks[node])
            if cls is not None:
                whole[cls] += list(err)
            times = np.array([e.t for e in mine])
            near = np.zeros(len(mine), dtype=bool)
            for t in true:
                near |= (times >= t) & (times <= t + AFTER_S)
            around += list(err[near])


def _score_walker(row: TurnRow, flagged: list[float], true: list[float], duration_s: float) -> None:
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


def _horizontal(ests: list[Estimate], track) -> np.ndarray:  # type: ignore[no-untyped-def]
    if not ests:
        return np.zeros(0)
    times = np.array([e.t for e in ests])
    truth = track.at(times)
    xy = np.array([e.xyz[:2] for e in ests])
    return np.linalg.norm(xy - truth[:, :2], axis=1)


def format_turns(rows: list[TurnRow], seeds: Sequence[int], duration_s: float) -> str:
    width = max([9, *(len(r.radio) + 1 for r in rows)])
    columns = [
        Col("radio", width, align="<"),
        Col("turns", 6),
        Col("recall", 7, ".0%"),
        *(Col(head, w, ".2f") for head, w in _TURN_COLUMNS),
        *(
            Col(f"{c} {s}", len(c) + 4, ".2f", before=" ", group="median m")
            for c in CLASSES
            for s in _SIDES
        ),
    ]
    med = lambda x: float(np.median(x)) if len(x) else float("nan")  # noqa: E731
    lines = [
        [
            r.radio,
            r.true_turns,
            r.detected / max(r.true_turns, 1),
            r.false_alarms / max(r.node_minutes, 1e-9),
            r.static_alarms / max(r.static_minutes, 1e-9),
            r.innovation_flags / max(r.node_minutes, 1e-9),
            med(r.delay_s),
            med(r.around_on_m),
            med(r.around_off_m),
            *(med((r.on_m if s == "on" else r.off_m)[c]) for c in CLASSES for s in _SIDES),
        ]
        for r in rows
    ]
    title = (
        f"Turn test, seeds {seeds[0]}-{seeds[-1]}, {duration_s:.0f} s: recall of the walking "
        f"hop1 nodes' true turns (a flag {EARLY_S:.0f} s before to {LATE_S:.0f} s after); false "
        "alarms per node-minute on straight walking (walk/min) and on static nodes (still/min), "
        "jumps/min the innovation check's share of walk/min; median delay; horizontal median "
        f"error (m) in the {AFTER_S:.0f} s after turns and per class, turn handling on and off"
    )
    turn_table = table(columns, lines, title=[title])
    return turn_table + "\n\n" + format_lifecycle([(r.radio, r.lifecycle) for r in rows], width)


_SIDES = ("on", "off")
_TURN_COLUMNS = (
    ("walk/min", 9),
    ("still/min", 10),
    ("jumps/min", 10),
    ("delay s", 8),
    ("after on", 9),
    ("after off", 10),
)
