"""Information kept (issue 24): is a static node's error late in a long log no worse than
early on? Online, every `--radio` profile, the TrackIO testbed's hop1 static nodes.

For each profile and seed: the median horizontal error of the static hop1 nodes' estimates
in an early window (by default 40-60 s, once every node has entered and its window filled)
and in the log's last minute, and their ratio (late / early: at most 1 is kept). Beside
each, the common-mode part: the length of the static nodes' mean error vector in the window
(the whole group shifted one way, as the UAV's GPS or an unobserved velocity moves it, and
not each node on its own).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.bench.harness import Col, grid, table
from fgloc.bench.trackio import run_method
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Truth
from fgloc.eval.metrics import truth_tracks
from fgloc.sim.trackio import SimOutput, TrackioScenario, simulate_trackio
from fgloc.world.radio import radio_names

GROUP = "hop1-static"
EARLY_S = (40.0, 60.0)
LATE_S = 60.0  # the last this many seconds of the log


@dataclass(frozen=True)
class KeptRow:
    radio: str
    seed: int
    early_m: float  # median horizontal error in the early window
    late_m: float  # ... in the last minute
    common_early_m: float  # the static nodes' mean error vector's length, early
    common_late_m: float  # ... late

    @property
    def ratio(self) -> float:
        return self.late_m / self.early_m if self.early_m > 0 else float("inf")


def window_errors(
    estimates: Sequence[Estimate], truth: Sequence[Truth], t0: float, span: tuple[float, float]
) -> tuple[float, float]:
    """The median horizontal error of the static hop1 nodes' estimates with `span[0] <= t -
    t0 < span[1]`, and the length of their mean error vector (nan without estimates)."""
    group = {tr.id: tr.group for tr in truth}
    tracks = truth_tracks(truth)
    rows = [e for e in estimates if group.get(e.id) == GROUP and span[0] <= e.t - t0 < span[1]]
    if not rows:
        return float("nan"), float("nan")
    err = np.array([np.asarray(e.xyz[:2]) - tracks[e.id].at(np.array([e.t]))[0][:2] for e in rows])
    return float(np.median(np.hypot(err[:, 0], err[:, 1]))), float(np.hypot(*err.mean(axis=0)))


def kept_bench(
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    radio: str = "families",
    log: Callable[[str], None] = print,
    early_s: tuple[float, float] = EARLY_S,
) -> list[KeptRow]:
    """One online run per profile and seed, `duration_s` long (the early window must end
    before the last minute starts)."""
    late = (duration_s - LATE_S, duration_s + 1.0)
    if early_s[1] > late[0]:
        raise ValueError(f"a {duration_s:g} s log has no last minute after {early_s[1]:g} s")

    def simulate(name: str, seed: int) -> SimOutput:
        return simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=name))

    rows = []
    for cell in grid(
        radio_names(radio),
        seeds,
        ["fgloc-online"],
        simulate,
        lambda m, sim: run_method(m, sim.records, config),
    ):
        t0 = cell.sim.scenario.t0_s
        early = window_errors(cell.result.estimates, cell.sim.truth, t0, early_s)
        last = window_errors(cell.result.estimates, cell.sim.truth, t0, late)
        rows.append(KeptRow(cell.profile, cell.seed, early[0], last[0], early[1], last[1]))
        log(f"  {cell.profile} seed {cell.seed} {cell.result.wall_s:7.2f} s")
    return rows


def format_kept(
    rows: Sequence[KeptRow], duration_s: float, early_s: tuple[float, float] = EARLY_S
) -> str:
    """One row per profile and seed; * marks a late error over the early one."""
    head = (
        f"Information kept, online, {duration_s:.0f} s logs: the hop1 static nodes' median "
        f"horizontal error (m) at {early_s[0]:.0f}-{early_s[1]:.0f} s and in the last "
        f"{LATE_S:.0f} s, and the common-mode part (the length of their mean error)"
    )
    cols = [
        Col("radio", 22, align="<"),
        Col("seed", 5),
        Col("early", 7, ".2f"),
        Col("late", 7, ".2f"),
        Col("late/early", 11),
        Col("common early", 13, ".2f"),
        Col("common late", 12, ".2f"),
    ]
    body = [
        [
            r.radio,
            str(r.seed),
            r.early_m,
            r.late_m,
            f"{r.ratio:.2f}" + ("*" if r.ratio > 1.0 else " "),
            r.common_early_m,
            r.common_late_m,
        ]
        for r in rows
    ]
    return table(cols, body, title=[head])
