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
from typing import Any

import numpy as np

from fgloc.bench.baselines.pnploc_lm import EpochLm, EpochLmConfig
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Estimate, Record, Truth
from fgloc.estimator.graphpool import WorkerPipes
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import iter_rounds
from fgloc.eval.metrics import CHI2_95, evaluate
from fgloc.pipeline.loop import SYSTEMS
from fgloc.sim.pnploc import PnplocOutput, PnplocScenario, simulate_pnploc
from fgloc.systems.pnploc.fleet import TagFleet, tag_of
from fgloc.systems.pnploc.tag import TagFilter
from fgloc.world.radio import radio_names
from fgloc.world.spaces import SPACES

METHODS = ("lm", "lm-selected", "fgloc-online", "fgloc-online-selected", "fgloc-tagfilter")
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
    if method == "fgloc-tagfilter":
        fleet = TagFleet(config)
        step = lambda rnd: fleet.round(rnd).estimates  # noqa: E731
    elif method.startswith("lm"):
        selection = SELECTION if method.endswith("selected") else {}
        lm = EpochLm(EpochLmConfig(epoch_s=sim.schedule.round_s, **selection))  # type: ignore[arg-type]
        step = lm.update
    else:
        if method.endswith("selected"):
            config = config.model_copy(
                update={"tdoa": config.tdoa.model_copy(update=dict(SELECTION))}
            )
        tracker = OnlineTracker(config, plugins=SYSTEMS)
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


WARMUP_S = 3.0


class ReplayWorker:
    """A bench worker: holds `copies` filters of each template tag and replays the template
    tags' rounds into all of them (the records reach it before the clock starts: what is
    timed is the estimator, not the routing of live traffic)."""

    def __init__(self, config: EstimatorConfig, anchors: list[Record], copies: dict[str, int]):
        self.filters = [
            (tag, TagFilter({}, config, tag)) for tag, n in copies.items() for _ in range(n)
        ]
        for _, f in self.filters:
            f.update(anchors)
        self.rounds: list[dict[str, list[Record]]] = []

    def handle(self, kind: str, payload: Any) -> Any:
        if kind == "load":
            self.rounds = payload
            return len(self.rounds)
        per_tag = self.rounds[payload]
        times = []
        for tag, f in self.filters:
            recs = per_tag.get(tag)
            if recs:
                start = time.perf_counter()
                f.update(recs)
                times.append(time.perf_counter() - start)
        return times


@dataclass
class TagScaleRow:
    workers: int
    tags: int
    updates: int
    wall_s: float
    update_ms: np.ndarray
    round_ms: np.ndarray
    period_s: float
    entry_ms: np.ndarray  # the updates of the first `WARMUP_S`, when every tag enters


def tag_scale_bench(
    n_tags: int,
    workers: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    distinct: int = 20,
    seed: int = 1,
) -> list[TagScaleRow]:
    """`n_tags` tags at the atrium's update rate: `distinct` simulated tags (half walking),
    each filtered by n_tags / distinct independent filters, over each worker count."""
    sc = PnplocScenario(
        space="atrium",
        seed=seed,
        duration_s=duration_s,
        n_walking=distinct // 2,
        n_static=distinct - distinct // 2,
    )
    sim = simulate_pnploc(sc)
    period = sim.schedule.round_s
    anchors: list[Record] = [r for r in sim.overheard if isinstance(r, Anchor)]
    rounds: list[dict[str, list[Record]]] = []
    for rnd in iter_rounds([r for r in sim.overheard if not isinstance(r, Anchor)], period):
        per_tag: dict[str, list[Record]] = defaultdict(list)
        for rec in rnd:
            per_tag[tag_of(rec)].append(rec)
        rounds.append(per_tag)
    tags = [t.id for t in sim.tags]
    rows = []
    for w in workers:
        shares = [
            {tag: _share(n_tags, len(tags), k, w, i) for k, tag in enumerate(tags)}
            for i in range(w)
        ]
        rows.append(_replay(w, shares, anchors, rounds, config, period))
    return rows


def _share(n_tags: int, n_templates: int, k: int, workers: int, i: int) -> int:
    """How many copies of template k worker i holds (the n_tags spread evenly)."""
    copies = n_tags // n_templates + (1 if k < n_tags % n_templates else 0)
    return copies // workers + (1 if i < copies % workers else 0)


def _replay(
    workers: int,
    shares: list[dict[str, int]],
    anchors: list[Record],
    rounds: list[dict[str, list[Record]]],
    config: EstimatorConfig,
    period_s: float,
) -> TagScaleRow:
    if workers == 1:
        local = ReplayWorker(config, anchors, shares[0])
        local.handle("load", rounds)
        ask: Callable[[int], list[float]] = lambda k: local.handle("round", k)  # noqa: E731
        pool = None
    else:
        pool = WorkerPipes(ReplayWorker, [(config, anchors, share) for share in shares])
        pool.ask({i: ("load", rounds) for i in range(workers)})

        def ask(k: int) -> list[float]:
            assert pool is not None
            answers = pool.ask({i: ("round", k) for i in range(workers)})
            return [t for a in answers.values() for t in a]

    update_s: list[float] = []
    round_s: list[float] = []
    entry_s: list[float] = []
    warm = int(np.ceil(WARMUP_S / period_s))
    try:
        for k in range(warm):  # every tag enters at once: timed apart
            entry_s += ask(k)
        start = time.perf_counter()
        for k in range(warm, len(rounds)):
            t0 = time.perf_counter()
            update_s += ask(k)
            round_s.append(time.perf_counter() - t0)
        wall = time.perf_counter() - start
    finally:
        if pool is not None:
            pool.close()
    return TagScaleRow(
        workers,
        sum(sum(s.values()) for s in shares),
        len(update_s),
        wall,
        np.asarray(update_s) * 1e3,
        np.asarray(round_s) * 1e3,
        period_s,
        np.asarray(entry_s) * 1e3,
    )


def format_tag_scale(rows: list[TagScaleRow]) -> str:
    head = (
        f"{'workers':>7}{'tags':>7}{'upd/s':>9}{'needed':>9}{'upd p50':>9}{'upd p99':>9}"
        f"{'round p99':>11}{'period':>8}{'real-time':>11}{'entry p99':>11}"
    )
    out = [
        "tag updates: one TagFilter update per tag per round of the atrium's schedule; "
        f"ms per update and per round after the first {WARMUP_S:g} s (when every tag "
        "enters at once: its updates' p99 last)",
        head,
        "-" * len(head),
    ]
    for r in rows:
        needed = r.tags / r.period_s
        rate = r.updates / r.wall_s
        realtime = len(r.round_ms) * r.period_s / r.wall_s
        out.append(
            f"{r.workers:>7}{r.tags:>7}{rate:>9.0f}{needed:>9.0f}"
            f"{np.percentile(r.update_ms, 50):>9.2f}{np.percentile(r.update_ms, 99):>9.2f}"
            f"{np.percentile(r.round_ms, 99):>11.1f}{1e3 * r.period_s:>8.0f}{realtime:>10.2f}x"
            f"{np.percentile(r.entry_ms, 99) if len(r.entry_ms) else np.nan:>11.1f}"
        )
    return "\n".join(out)
