"""`fgloc bench pnploc`: simulated PnPLoc deployments (`fgloc.sim.pnploc`), seeds side by side,
for the paper's per-epoch Levenberg-Marquardt (without and with its anchor selection) and
fgloc's online tracker (without and with anchor selection), per space and radio profile.

Every method reads the same overheard-TWR log (`log.jsonl`: each converts the intervals to
TDoAs itself). Per space and profile: horizontal error p50/p75/p90 per class of tag
(walking, static), the share of truths inside the 95 % ellipse, the update rate a tag gets
(estimates per second that were measured, not coasted), the latency per round of records
and the tag updates per second of processing.

Anchor selection, in both: TDoAs heard below `SELECTION["min_rx_dbm"]` dropped, at most
`SELECTION["max_anchors"]` anchors with the best GDOP, solutions beyond
`SELECTION["max_gdop"]` rejected (LM) or flagged (fgloc). The values are a DW1000's
reliable-timestamp level, the six anchors the paper's figures show around a tag, and the
GDOP of 5 where GNSS calls geometry fair; none was fitted to this simulator.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.baselines.pnploc_lm import EpochLm, EpochLmConfig
from fgloc.config import EstimatorConfig
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval import CHI2_95, evaluate
from fgloc.measurements import Estimate, Record, Truth
from fgloc.sim.pnploc import PnplocOutput, PnplocScenario, simulate_pnploc
from fgloc.sim.radio import radio_names
from fgloc.sim.spaces import SPACES

METHODS = ("lm", "lm-selected", "fgloc-online", "fgloc-online-selected")
SELECTION: dict[str, float] = {"min_rx_dbm": -85.0, "max_anchors": 6, "max_gdop": 5.0}
CLASSES = ("mobile", "static")


@dataclass
class PnplocStats:
    """One method under one space and profile, seeds pooled."""

    method: str
    errors_h: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    nees_h: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    latency_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    measured: int = 0  # estimates from new measurements (not coasted)
    tag_seconds: float = 0.0


def run_pnploc_method(
    method: str, sim: PnplocOutput, config: EstimatorConfig
) -> tuple[list[Estimate], list[float], float]:
    """Estimates, the latency of each round of records, and the wall time of one method."""
    period = config.online.round_period_s
    step: Callable[[list[Record]], list[Estimate]]
    if method.startswith("lm"):
        selection = SELECTION if method.endswith("selected") else {}
        lm = EpochLm(EpochLmConfig(epoch_s=sim.schedule.round_s, **selection))  # type: ignore[arg-type]
        step = lm.update
    else:
        if method.endswith("selected"):
            config = config.model_copy(
                update={"tdoa": config.tdoa.model_copy(update=dict(SELECTION))}
            )
        tracker = OnlineTracker(config)
        step = lambda rnd: tracker.update(rnd).estimates  # noqa: E731
    estimates: list[Estimate] = []
    latency = []
    start = time.perf_counter()
    for rnd in iter_rounds(sim.overheard, period):
        t0 = time.perf_counter()
        estimates += step(rnd)
        latency.append(time.perf_counter() - t0)
    if method.startswith("lm"):
        estimates += lm.finish()
    return estimates, latency, time.perf_counter() - start


def pnploc_bench(
    spaces: Sequence[str],
    radio: str,
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    methods: Sequence[str] = METHODS,
    log: Callable[[str], None] = print,
) -> dict[tuple[str, str], list[PnplocStats]]:
    """Every method over every seed, per (space, profile)."""
    out: dict[tuple[str, str], list[PnplocStats]] = {}
    for space in spaces:
        for name in radio_names(radio):
            per = {m: PnplocStats(m) for m in methods}
            for seed in seeds:
                sc = PnplocScenario(seed=seed, space=space, radio=name, duration_s=duration_s)
                sim = simulate_pnploc(sc)
                for method in methods:
                    estimates, latency, wall = run_pnploc_method(method, sim, config)
                    _accumulate(per[method], estimates, latency, wall, sim)
                    log(f"  {space} {name} seed {seed} {method:<22} {wall:6.1f} s")
            out[(space, name)] = list(per.values())
    return out


def _accumulate(
    stats: PnplocStats,
    estimates: list[Estimate],
    latency: list[float],
    wall_s: float,
    sim: PnplocOutput,
) -> None:
    truth: Sequence[Truth] = sim.truth
    span = (sim.scenario.t0_s, sim.scenario.t0_s + sim.scenario.duration_s)
    result = evaluate(estimates, truth, span)
    for group in CLASSES:
        if group in result.errors_h:
            stats.errors_h[group].append(result.errors_h[group])
            stats.nees_h[group].append(result.nees_h[group])
    stats.latency_s += latency
    stats.wall_s += wall_s
    stats.measured += sum(1 for e in estimates if not e.extra.get("coasted"))
    stats.tag_seconds += len(sim.tags) * sim.scenario.duration_s


def format_pnploc(results: dict[tuple[str, str], list[PnplocStats]]) -> str:
    blocks = []
    for (space, radio), rows in results.items():
        area = SPACES[space]().area_m2
        head = (
            f"{'method':<23}"
            + "".join(f"{c[:6] + ' p50':>11}{'p75':>6}{'p90':>6}{'in95':>7}" for c in CLASSES)
            + f"{'upd/s':>7}{'lat p50':>8}{'lat p99':>8}{'tag upd/s':>10}"
        )
        lines = [
            f"{space} ({area:.0f} m²), radio profile '{radio}': horizontal error (m), share "
            "inside the 95 % ellipse; updates per tag per second; ms per round of records",
            head,
            "-" * len(head),
        ]
        lines += [_row(s) for s in rows]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _row(s: PnplocStats) -> str:
    cells = ""
    for c in CLASSES:
        e = np.concatenate(s.errors_h[c]) if s.errors_h[c] else np.zeros(0)
        nees = np.concatenate(s.nees_h[c]) if s.nees_h[c] else np.zeros(0)
        if len(e):
            p50, p75, p90 = np.percentile(e, [50, 75, 90])
            in95 = f"{100 * float(np.mean(nees <= CHI2_95[2])):.0f}%" if len(nees) else "-"
            cells += f"{p50:>11.2f}{p75:>6.2f}{p90:>6.2f}{in95:>7}"
        else:
            cells += f"{'-':>11}{'-':>6}{'-':>6}{'-':>7}"
    lat = np.asarray(s.latency_s) * 1e3
    p50, p99 = np.percentile(lat, [50, 99]) if len(lat) else (np.nan, np.nan)
    rate = s.measured / s.tag_seconds if s.tag_seconds else np.nan
    throughput = s.measured / s.wall_s if s.wall_s else np.nan
    return f"{s.method:<23}{cells}{rate:>7.1f}{p50:>8.1f}{p99:>8.1f}{throughput:>10.0f}"
