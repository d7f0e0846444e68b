"""TrackIO's lifecycle decisions online, scored against the simulator's truth (printed by
`fgloc bench turns` under its turn table, from the same runs).

In the simulated testbed every indoor node is heard from the start to the end: each should
enter once, near its truth and on the right side of the UAV's line; nothing should retire.
So per node: a *miss* is a node that never entered; a *bad entry* a first estimate more than
`BAD_ENTRY_M` off; a *wrong mirror* a first estimate closer to the truth's reflection through
the UAV's flight line than to the truth (and `BAD_ENTRY_M` off); every re-entry is a false
retirement (`fgloc.estimator.lifecycle.retire_lost`, the silence the simulator never makes)
followed by a new entry, and a node lost at the end is a retirement never undone."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.bench.harness import Col, table
from fgloc.core.records import Estimate, Range
from fgloc.estimator.online import OnlineTracker
from fgloc.eval.metrics import truth_tracks
from fgloc.sim.testbed import FACES
from fgloc.sim.trackio import SimOutput

BAD_ENTRY_M = 3.0
ENTERED = "nodes entered from an aperture"


@dataclass
class LifecycleRow:
    nodes: int = 0
    missed: int = 0
    bad_entries: int = 0
    wrong_mirror: int = 0
    reentries: int = 0
    lost_at_end: int = 0
    node_minutes: float = 0.0
    entry_delay_s: list[float] = field(default_factory=list)
    entry_error_m: list[float] = field(default_factory=list)


def score_lifecycle(
    row: LifecycleRow, sim: SimOutput, estimates: Sequence[Estimate], tracker: OnlineTracker
) -> None:
    """One seed's entries, re-entries and retirements against its truth."""
    groups = {t.id: t.group or "" for t in sim.truth if t.group != "uav"}
    first_heard: dict[str, float] = {}
    for rec in sim.records:
        if isinstance(rec, Range):
            for n in (rec.a, rec.b):
                if n in groups and n not in first_heard:
                    first_heard[n] = rec.t
    first_est: dict[str, Estimate] = {}
    for e in estimates:
        if e.id in groups and (e.id not in first_est or e.t < first_est[e.id].t):
            first_est[e.id] = e
    span = sim.scenario.duration_s / 60.0
    (x0, y0), (x1, y1) = FACES[0].line
    line_p, line_u = np.array([x0, y0]), np.array([x1 - x0, y1 - y0]) / np.hypot(x1 - x0, y1 - y0)
    truth_at = _truth_lookup(sim)
    for node in sorted(groups):
        row.nodes += 1
        row.node_minutes += span
        est = first_est.get(node)
        if est is None:
            row.missed += 1
            continue
        row.entry_delay_s.append(est.t - first_heard.get(node, est.t))
        truth_xy = truth_at(node, est.t)
        err = float(np.linalg.norm(np.array(est.xyz[:2]) - truth_xy))
        row.entry_error_m.append(err)
        if err > BAD_ENTRY_M:
            row.bad_entries += 1
            rel = truth_xy - line_p
            mirrored = line_p + 2.0 * (rel @ line_u) * line_u - rel
            if float(np.linalg.norm(np.array(est.xyz[:2]) - mirrored)) < err:
                row.wrong_mirror += 1
    entered = tracker.frontend.counts[ENTERED]
    row.reentries += max(entered - len(first_est), 0)
    row.lost_at_end += sum(1 for s in tracker.status() if s.node_id in groups and s.state == "lost")


def _truth_lookup(sim: SimOutput):  # type: ignore[no-untyped-def]
    tracks = truth_tracks(sim.truth)
    return lambda node, t: tracks[node].at(np.array([t]))[0, :2]


def format_lifecycle(rows: Sequence[tuple[str, LifecycleRow]], width: int) -> str:
    med = lambda x: float(np.median(x)) if len(x) else float("nan")  # noqa: E731
    columns = [
        Col("radio", width, align="<"),
        Col("nodes", 6),
        Col("missed", 7),
        Col("bad entry", 10),
        Col("mirror", 7),
        Col("re-entries", 11),
        Col("lost", 5),
        Col("retire/min", 11, ".2f"),
        Col("delay s", 8, ".1f"),
        Col("entry m", 8, ".2f"),
    ]
    lines = [
        [
            name,
            r.nodes,
            r.missed,
            r.bad_entries,
            r.wrong_mirror,
            r.reentries,
            r.lost_at_end,
            (r.reentries + r.lost_at_end) / max(r.node_minutes, 1e-9),
            med(r.entry_delay_s),
            med(r.entry_error_m),
        ]
        for name, r in rows
    ]
    title = (
        "Entry, re-entry, retire, mirror (indoor nodes, all heard throughout): nodes never "
        f"entered; first estimates over {BAD_ENTRY_M:.0f} m off, and of those on the mirror "
        "side of the UAV's line; re-entries and nodes lost at the end (each a false "
        "retirement), per node-minute; median entry delay after first heard and entry error"
    )
    return table(columns, lines, title=[title])
