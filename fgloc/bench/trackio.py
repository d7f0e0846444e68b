"""`fgloc bench trackio`: the simulated TrackIO testbed, seeds side by side, for naive
multilateration, TrackIO's location-velocity solver, fgloc online and fgloc batch, under one
or several radio profiles (`fgloc.world.radio.PROFILES`); then how the online update time grows
with the number of nodes, and the batch time of a long log.

Per profile, two tables: the horizontal error per class (median, p90, RMSE), with two
reference rows that no estimator can beat on its own data: the static-node oracle (a Huber
fit of each static node to the TRUE positions of what it ranged, `fgloc.bench.baselines.oracle`)
and the UAV's raw GPS fixes; then the covariance consistency per class (share of truths
inside the 95 % ellipse, horizontal NEES), coverage and latency.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.bench.baselines.oracle import oracle_static_fits
from fgloc.bench.baselines.trackio import BaselineTracker
from fgloc.bench.harness import Col, grid, table
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError
from fgloc.core.records import Estimate, Fix, Record, Truth
from fgloc.estimator.rounds import drive
from fgloc.eval.metrics import CHI2_95, evaluate, truth_tracks
from fgloc.pipeline.loop import make_smoother, make_tracker
from fgloc.sim.trackio import UAV_ID, SimOutput, TrackioScenario, simulate_trackio
from fgloc.world.radio import radio_names, radio_profile

METHODS = (
    "naive",
    "trackio",
    "fgloc-online",
    "fgloc-online-nocov",
    "fgloc-online-decoupled",
    "fgloc-batch",
)
REFERENCES = {"oracle": "oracle (uses truth)", "gps": "gps fixes (raw)"}
CLASSES = {
    "static": ("hop1-static",),
    "walking": ("hop1-walking",),
    "hop2": ("hop2-static", "hop2-walking"),
    "uav": ("uav",),
}


@dataclass
class MethodRun:
    estimates: list[Estimate]
    round_latency_s: list[float]
    wall_s: float
    rounds: int


@dataclass
class MethodStats:
    """One method's (or reference row's) numbers under one radio profile, seeds pooled."""

    errors: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    coverage: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    latency_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    rounds: int = 0
    nees_h: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    method: str = ""
    radio: str = "typical"


def run_method(method: str, records: Sequence[Record], config: EstimatorConfig) -> MethodRun:
    """Run one method over one log, timing every round (batch: the whole solve)."""
    period = config.online.round_period_s
    if method == "fgloc-batch":
        start = time.perf_counter()
        res = make_smoother(config).smooth(records)
        wall = time.perf_counter() - start
        return MethodRun(res.estimates, [wall / max(res.rounds, 1)], wall, res.rounds)
    step: Callable[[list[Record]], list[Estimate]]
    if method.startswith("fgloc-online"):
        # -nocov: the same tracker, estimates without covariances; -decoupled: the UAV in a
        # graph of its own and the nodes in shards, in this process
        update: dict[str, object] = {"engine": "joint"}
        if method.endswith("nocov"):
            update["covariance"] = False
        if method.endswith("decoupled"):
            update = {"engine": "decoupled", "workers": 1}
        online = config.online.model_copy(update=update)
        tracker = make_tracker(config.model_copy(update={"online": online}))
        step = lambda rnd: tracker.update(rnd).estimates  # noqa: E731
    else:
        baseline = BaselineTracker(method, period_s=period)
        step = baseline.update
    estimates, latency = [], []
    start = time.perf_counter()
    for _, out, seconds in drive(step, records, period):
        estimates += out
        latency.append(seconds)
    return MethodRun(estimates, latency, time.perf_counter() - start, len(latency))


def accuracy_bench(
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    methods: Sequence[str] = METHODS,
    log: Callable[[str], None] = print,
    radio: str = "typical",
    references: bool = True,
) -> dict[str, MethodStats]:
    """Every method over every seed under the radio profile(s) `radio` (a name, a comma
    list, or `all`), plus the reference rows. Keys are the method names when `radio` is one
    profile, `profile/method` otherwise; `format_accuracy` prints one table per profile."""
    names = radio_names(radio)
    refs = (*REFERENCES,) if references else ()
    per = {
        name: {m: MethodStats(method=m, radio=name) for m in (*methods, *refs)} for name in names
    }

    def simulate(name: str, seed: int) -> SimOutput:
        return simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, radio=name))

    def run(method: str, sim: SimOutput) -> MethodRun | None:
        return None if method == _REFERENCES else run_method(method, sim.records, config)

    runs = [*methods, *([_REFERENCES] if references else [])]
    for cell in grid(names, seeds, runs, simulate, run):
        if cell.result is None:
            _accumulate_references(per[cell.profile], cell.sim)
            continue
        span = (cell.sim.scenario.t0_s, cell.sim.scenario.t0_s + duration_s)
        _accumulate(per[cell.profile][cell.method], cell.result, cell.sim.truth, span)
        log(f"  {cell.profile} seed {cell.seed} {cell.method:<18} {cell.result.wall_s:7.2f} s")
    return {
        (m if len(names) == 1 else f"{name}/{m}"): s for name in names for m, s in per[name].items()
    }


_REFERENCES = "references"  # the reference rows of a seed, in `grid`'s run after the methods


def _accumulate(
    stats: MethodStats, run: MethodRun, truth: Sequence[Truth], span: tuple[float, float]
) -> None:
    result = evaluate(run.estimates, truth, span)
    by_group = result.by_group()
    for name, groups in CLASSES.items():
        for g in groups:
            if g in result.errors_h:
                stats.errors[name].append(result.errors_h[g])
                stats.nees_h[name].append(result.nees_h[g])
                stats.coverage[name].append(by_group[g].coverage)
    stats.latency_s += run.round_latency_s
    stats.wall_s += run.wall_s
    stats.rounds += run.rounds


def _accumulate_references(per: dict[str, MethodStats], sim: SimOutput) -> None:
    """The oracle's static errors (hop2: static hop2 nodes only) and the raw GPS error."""
    for fit in oracle_static_fits(sim.records, sim.truth):
        name = next(c for c, groups in CLASSES.items() if fit.group in groups)
        per["oracle"].errors[name].append(np.array([fit.error_h_m]))
    uav = truth_tracks(t for t in sim.truth if t.id == UAV_ID)[UAV_ID]
    fixes = [f for f in sim.records if isinstance(f, Fix) and f.id == UAV_ID]
    diff = np.array([f.xyz for f in fixes]) - uav.at(np.array([f.t for f in fixes]))
    per["gps"].errors["uav"].append(np.linalg.norm(diff[:, :2], axis=1))


def format_accuracy(stats: dict[str, MethodStats]) -> str:
    """Per radio profile: the error table, then consistency, coverage and latency."""
    radios = list(dict.fromkeys(s.radio for s in stats.values()))
    blocks = []
    for radio in radios:
        rows = [s for s in stats.values() if s.radio == radio]
        blocks.append(
            "\n".join([_profile_line(radio), _error_table(rows), "", _consistency_table(rows)])
        )
    return "\n\n".join(blocks)


# issue 24's online targets per class (m), and the honest share inside the 95 % ellipse
TARGETS_M = {"static": 0.5, "walking": 0.8, "hop2": 1.2}
IN95_OK = (0.90, 0.98)


def format_targets(stats: dict[str, MethodStats]) -> str:
    """One line per profile and fgloc method: the class medians, the share of truths inside
    the 95 % ellipse (nodes pooled), batch static against the oracle, and whether each meets
    its target (`*` marks a miss)."""
    columns = [Col("profile", 26, align="<"), Col("method", 13, align="<")]
    columns += [Col(f"{c} med", 11, before=" ") for c in TARGETS_M]
    columns += [Col("in95", 8, before=" "), Col("NEES", 6), Col("static/oracle", 14)]
    by_radio: dict[str, dict[str, MethodStats]] = defaultdict(dict)
    for st in stats.values():
        by_radio[st.radio][st.method] = st
    lines: list[list[object]] = []
    for radio, methods in by_radio.items():
        oracle = (
            _error_cells(methods["oracle"].errors["static"])[0] if "oracle" in methods else None
        )
        for m in ("fgloc-online", "fgloc-online-decoupled", "fgloc-batch"):
            if m not in methods:
                continue
            st, cells = methods[m], []
            for c, goal in TARGETS_M.items():
                med = _error_cells(st.errors[c])[0]
                miss = med is not None and m != "fgloc-batch" and med > goal
                cells.append("-" if med is None else f"{med:.2f}{'*' if miss else ' '}")
            nees = [a for c in TARGETS_M for a in st.nees_h[c]]
            pooled = np.concatenate(nees) if nees else np.zeros(0)
            share = _share_in95(pooled) if len(pooled) else np.nan
            ok = IN95_OK[0] <= share <= IN95_OK[1]
            in95 = "-" if np.isnan(share) else f"{100 * share:.1f}%{' ' if ok else '*'}"
            nees_mean = f"{np.mean(pooled):.2f}" if len(pooled) else "-"
            static = _error_cells(st.errors["static"])[0]
            ratio = "-"
            if m == "fgloc-batch" and oracle and static is not None:
                ratio = f"{static / oracle:.1f}x"
            lines.append([radio, m, *cells, in95, nees_mean, ratio])
    title = (
        "targets (issue 24): online medians static <= 0.5, walking <= 0.8, hop2 <= 1.2 m; "
        "90-98 % inside the 95 % ellipse; * marks a miss"
    )
    return table(columns, lines, title=[title])


def _profile_line(radio: str) -> str:
    p = radio_profile(radio)
    if "+" in radio:
        return (
            f"radio profile '{radio}': noise family (fgloc.world.noise) on range sigma "
            f"{p.sigma_m:.2f} m (declared {p.declared_sigma_m:.2f} m), GPS bias {p.gps_bias_m:g} m"
        )
    return (
        f"radio profile '{radio}': range sigma {p.sigma_m:.2f} m, {100 * p.outlier_prob:.1f} % "
        f"outliers up to +{p.outlier_max_m:g} m, GPS bias {p.gps_bias_m:g} m over "
        f"{p.gps_tau_s:g} s\n  NLOS on {100 * p.nlos_share:.0f} % of wall crossings in "
        f"{p.nlos_coherence_s:g} s episodes, mean excess {p.nlos_scale:g} x the wall's "
        f"(at most {p.nlos_max_m:g} m)"
    )


def _error_table(rows: list[MethodStats]) -> str:
    columns = [Col("method", 20, align="<")]
    for k, c in enumerate(CLASSES):
        columns += [
            Col("med", 6, ".2f", before=" " if k else "", group=c),
            Col("p90", 6, ".2f", group=c),
            Col("rmse", 6, ".2f", group=c),
        ]
    lines: list[list[object]] = [[REFERENCES.get(s.method, s.method)] for s in rows]
    for line, s in zip(lines, rows, strict=True):
        for c in CLASSES:
            line += _error_cells(s.errors[c])
    oracle = any(s.method == "oracle" for s in rows)
    return table(
        columns,
        lines,
        title=["horizontal error (m) per class, seeds pooled"],
        notes=["oracle: each static node fitted to the true positions it ranged (hop2: static)"]
        * oracle,
    )


def _error_cells(arrays: list[np.ndarray]) -> list[float | None]:
    e = np.concatenate(arrays) if arrays else np.zeros(0)
    if not len(e):
        return [None, None, None]
    med, p90 = np.percentile(e, [50, 90])
    return [med, p90, np.sqrt(np.mean(e**2))]


def _consistency_table(rows: list[MethodStats]) -> str:
    columns = [Col("method", 19, align="<")]
    for k, c in enumerate(CLASSES):
        columns += [Col("in95", 6, before=" " if k else "", group=c), Col("NEES", 6, group=c)]
    columns += [
        Col("cover", 7, before=" "),
        Col("lat p50", 8, ".1f"),
        Col("lat p99", 8, ".1f"),
        Col("rnd/s", 6, ".0f"),
    ]
    lines = []
    for s in (s for s in rows if s.method not in REFERENCES):
        cells = [v for c in CLASSES for v in _consistency_cells(s.nees_h[c])]
        cover = [v for c in ("static", "walking", "hop2") for v in s.coverage[c]]
        lat = np.asarray(s.latency_s) * 1e3
        p50, p99 = np.percentile(lat, [50, 99]) if len(lat) else (np.nan, np.nan)
        rate = s.rounds / s.wall_s if s.wall_s else np.nan
        lines.append(
            [s.method, *cells, _pct(float(np.mean(cover)) if cover else np.nan), p50, p99, rate]
        )
    title = (
        "share inside the 95 % ellipse and mean NEES, horizontal (honest: 95 %, 2); coverage; "
        "ms per round"
    )
    return table(columns, lines, title=[title])


def _consistency_cells(arrays: list[np.ndarray]) -> list[str | None]:
    nees = np.concatenate(arrays) if arrays else np.zeros(0)
    if not len(nees):
        return [None, None]
    mean = float(np.mean(nees))
    shown = f"{mean:.2f}" if mean < 10 else f"{mean:.1f}" if mean < 100 else f"{mean:.0f}"
    return [_pct(_share_in95(nees)), shown]


def _share_in95(nees_h: np.ndarray) -> float:
    """The share of horizontal NEES values inside the 95 % ellipse (2 degrees of freedom)."""
    return float(np.mean(nees_h <= CHI2_95[2]))


def _pct(share: float) -> str:
    return "-" if np.isnan(share) else f"{100 * share:.1f}%"


def long_batch_bench(
    hours: float, config: EstimatorConfig, seed: int = 1
) -> tuple[float, float, int]:
    """Seconds to simulate and seconds to smooth `hours` of the nine-node testbed."""
    start = time.perf_counter()
    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=3600.0 * hours))
    sim_s = time.perf_counter() - start
    run = run_method("fgloc-batch", sim.records, config)
    return sim_s, run.wall_s, len(sim.records)


def seed_range(spec: str) -> list[int]:
    """Seeds from 'first-last', one number or a comma list of them (the CLI's `--seeds`);
    a bad spec (not numbers, a range that runs backwards) is a ConfigError."""
    from fgloc.core.lists import seeds_from

    try:
        return seeds_from(spec)
    except ValueError as err:
        raise ConfigError(f"seeds {spec!r}: {err}") from None
