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

With `noises` (TDoA noise families of `fgloc.sim.pnploc_noise`), every cell is run under each
family, and `format_selection` says per family what anchor selection does to the error: a
decision that does not pay off on every family stays off by default (`tdoa.max_anchors`,
`tdoa.min_rx_dbm` are unset in the default configuration).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgloc.bench.baselines.pnploc_lm import EpochLm, EpochLmConfig
from fgloc.bench.harness import Col, grid, table
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Estimate, Record, Truth, TwrOverheard
from fgloc.estimator.graphpool import WorkerPipes
from fgloc.estimator.rounds import drive
from fgloc.eval.metrics import CHI2_95, COVERAGE_TOLERANCE_S, evaluate
from fgloc.pipeline.loop import make_tracker
from fgloc.sim.pnploc import PnplocOutput, PnplocScenario, simulate_pnploc
from fgloc.sim.pnploc_noise import NoiseSpec
from fgloc.systems.pnploc.fleet import tag_of
from fgloc.systems.pnploc.tag import TagFilter
from fgloc.world.radio import radio_names
from fgloc.world.spaces import SPACES

METHODS = ("lm", "lm-selected", "fgloc-online", "fgloc-online-selected", "fgloc-tagfilter")
SELECTION: dict[str, float] = {"min_rx_dbm": -85.0, "max_anchors": 6, "max_gdop": 5.0}
CLASSES = ("mobile", "static")
COVERAGE_ANCHORS = 4  # coverage counts from when a tag has heard this many anchors
BenchKey = tuple[str, str, str]  # space, radio profile, noise family ("profile": the profile's)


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
    covered: int = 0  # truth times with an estimate, once the tag heard `COVERAGE_ANCHORS`
    coverable: int = 0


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
        # fgloc-tagfilter: one filter per tag, in this process; else the joint graph
        online: dict[str, object] = {"engine": "joint"}
        if method == "fgloc-tagfilter":
            online = {"engine": "tagfilter", "workers": 1}
        update: dict[str, object] = {"online": config.online.model_copy(update=online)}
        if method.endswith("selected"):
            update["tdoa"] = config.tdoa.model_copy(update=dict(SELECTION))
        tracker = make_tracker(config.model_copy(update=update))
        step = lambda rnd: tracker.update(rnd).estimates  # noqa: E731
    estimates: list[Estimate] = []
    latency = []
    start = time.perf_counter()
    for _, out, seconds in drive(step, sim.overheard, period):
        estimates += out
        latency.append(seconds)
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
    noises: Sequence[NoiseSpec | None] = (None,),
) -> dict[BenchKey, list[PnplocStats]]:
    """Every method over every seed, per (space, profile, noise family)."""
    profiles = [
        (space, name, str(noise) if noise else "profile")
        for space in spaces
        for name in radio_names(radio)
        for noise in noises
    ]
    per = {p: {m: PnplocStats(m) for m in methods} for p in profiles}

    def simulate(profile: BenchKey, seed: int) -> PnplocOutput:
        space, name, noise = profile
        return simulate_pnploc(
            PnplocScenario(
                seed=seed,
                space=space,
                radio=name,
                duration_s=duration_s,
                noise=None if noise == "profile" else noise,
            )
        )

    def run(method: str, sim: PnplocOutput) -> tuple[list[Estimate], list[float], float]:
        return run_pnploc_method(method, sim, config)

    for cell in grid(profiles, seeds, methods, simulate, run):
        _accumulate(per[cell.profile][cell.method], *cell.result, cell.sim)
        space, name, noise = cell.profile
        wall = cell.result[2]
        log(f"  {space} {name} {noise} seed {cell.seed} {cell.method:<22} {wall:6.1f} s")
    return {p: list(stats.values()) for p, stats in per.items()}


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
    heard = _heard_enough(sim)
    times: dict[str, list[float]] = defaultdict(list)
    for e in estimates:
        times[e.id].append(e.t)
    for tr in truth:
        if tr.id in heard and tr.t >= heard[tr.id] and tr.t <= span[1]:
            stats.coverable += 1
            near = np.asarray(times.get(tr.id, []))
            stats.covered += bool(len(near) and np.min(np.abs(near - tr.t)) <= COVERAGE_TOLERANCE_S)


def _heard_enough(sim: PnplocOutput) -> dict[str, float]:
    """When each tag had heard exchanges with `COVERAGE_ANCHORS` distinct anchors."""
    anchors: dict[str, set[str]] = defaultdict(set)
    out: dict[str, float] = {}
    for rec in sim.overheard:
        if not isinstance(rec, TwrOverheard) or rec.tag in out:
            continue
        anchors[rec.tag].update((rec.a, rec.b))
        if len(anchors[rec.tag]) >= COVERAGE_ANCHORS:
            out[rec.tag] = rec.t
    return out


def format_pnploc(results: dict[BenchKey, list[PnplocStats]]) -> str:
    columns = [Col("method", 23, align="<")]
    for c in CLASSES:
        columns += [
            Col(c[:6] + " p50", 11, ".2f"),
            Col("p75", 6, ".2f"),
            Col("p90", 6, ".2f"),
            Col("in95", 7),
        ]
    columns += [
        Col("cover", 6, lambda v: f"{100 * v:.0f}%"),
        Col("upd/s", 7, ".1f"),
        Col("lat p50", 8, ".1f"),
        Col("lat p99", 8, ".1f"),
        Col("tag upd/s", 10, ".0f"),
    ]
    blocks = []
    for (space, radio, noise), rows in results.items():
        area = SPACES[space]().area_m2
        title = (
            f"{space} ({area:.0f} m²), radio profile '{radio}', noise '{noise}': horizontal "
            "error (m), share inside the 95 % ellipse; coverage once a tag heard "
            f"{COVERAGE_ANCHORS} anchors; updates per tag per second; ms per round of records"
        )
        blocks.append(table(columns, [_row(s) for s in rows], title=[title]))
    return "\n\n".join(blocks)


def _row(s: PnplocStats) -> list[object]:
    cells: list[object] = [s.method]
    for c in CLASSES:
        e = np.concatenate(s.errors_h[c]) if s.errors_h[c] else np.zeros(0)
        nees = np.concatenate(s.nees_h[c]) if s.nees_h[c] else np.zeros(0)
        if len(e):
            p50, p75, p90 = np.percentile(e, [50, 75, 90])
            in95 = f"{100 * float(np.mean(nees <= CHI2_95[2])):.0f}%" if len(nees) else "-"
            cells += [p50, p75, p90, in95]
        else:
            cells += [None, None, None, None]
    lat = np.asarray(s.latency_s) * 1e3
    p50, p99 = np.percentile(lat, [50, 99]) if len(lat) else (np.nan, np.nan)
    rate = s.measured / s.tag_seconds if s.tag_seconds else np.nan
    throughput = s.measured / s.wall_s if s.wall_s else np.nan
    cover = s.covered / s.coverable if s.coverable else None
    return [*cells, cover, rate, p50, p99, throughput]


SELECTION_PAIRS = (("lm", "lm-selected"), ("fgloc-online", "fgloc-online-selected"))


def _pooled(s: PnplocStats) -> np.ndarray:
    parts = [e for c in CLASSES for e in s.errors_h[c]]
    return np.concatenate(parts) if parts else np.zeros(0)


def selection_rows(results: dict[BenchKey, list[PnplocStats]]) -> list[list[object]]:
    """Per cell and per estimator that has both rows: p75 and p90 (every tag pooled) without
    and with anchor selection, and whether selection paid off (neither got worse)."""
    rows: list[list[object]] = []
    for (space, radio, noise), stats in results.items():
        by = {s.method: _pooled(s) for s in stats}
        for plain, selected in SELECTION_PAIRS:
            if plain in by and selected in by and len(by[plain]) and len(by[selected]):
                off = np.percentile(by[plain], [75, 90])
                on = np.percentile(by[selected], [75, 90])
                pays = bool(np.all(on <= off))
                rows.append([f"{space}/{radio}/{noise}", plain, *off, *on, pays])
    return rows


def format_selection(results: dict[BenchKey, list[PnplocStats]]) -> str:
    """Anchor selection as a decision: what it does per noise family."""
    rows = selection_rows(results)
    if not rows:
        return ""
    columns = [
        Col("space/radio/noise", 34, align="<"),
        Col("estimator", 14, align="<"),
        Col("off p75", 8, ".2f"),
        Col("p90", 6, ".2f"),
        Col("on p75", 8, ".2f"),
        Col("p90", 6, ".2f"),
        Col("pays", 5, lambda v: "yes" if v else "no"),
    ]
    always = all(bool(r[-1]) for r in rows)
    title = (
        "anchor selection (SELECTION) per noise family, horizontal error of every tag (m): "
        + ("it paid off on every family" if always else "it does not pay off on every family")
        + "; off by default"
    )
    return table(columns, rows, title=[title])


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
    measured = [r for r in sim.overheard if not isinstance(r, Anchor)]
    rounds = [per_tag for _, per_tag, _ in drive(_by_tag, measured, period)]
    tags = [t.id for t in sim.tags]
    rows = []
    for w in workers:
        shares = [
            {tag: _share(n_tags, len(tags), k, w, i) for k, tag in enumerate(tags)}
            for i in range(w)
        ]
        rows.append(_replay(w, shares, anchors, rounds, config, period))
    return rows


def _by_tag(rnd: list[Record]) -> dict[str, list[Record]]:
    per_tag: dict[str, list[Record]] = defaultdict(list)
    for rec in rnd:
        per_tag[tag_of(rec)].append(rec)
    return per_tag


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
    columns = [
        Col("workers", 7),
        Col("tags", 7),
        Col("upd/s", 9, ".0f"),
        Col("needed", 9, ".0f"),
        Col("upd p50", 9, ".2f"),
        Col("upd p99", 9, ".2f"),
        Col("round p99", 11, ".1f"),
        Col("period", 8, ".0f"),
        Col("real-time", 11, lambda v: f"{v:.2f}x"),
        Col("entry p99", 11, ".1f"),
    ]
    lines = [
        [
            r.workers,
            r.tags,
            r.updates / r.wall_s,
            r.tags / r.period_s,
            np.percentile(r.update_ms, 50),
            np.percentile(r.update_ms, 99),
            np.percentile(r.round_ms, 99),
            1e3 * r.period_s,
            len(r.round_ms) * r.period_s / r.wall_s,
            np.percentile(r.entry_ms, 99) if len(r.entry_ms) else np.nan,
        ]
        for r in rows
    ]
    title = (
        "tag updates: one TagFilter update per tag per round of the atrium's schedule; "
        f"ms per update and per round after the first {WARMUP_S:g} s (when every tag "
        "enters at once: its updates' p99 last)"
    )
    return table(columns, lines, title=[title])
