"""`fgloc bench memory` and `fgloc bench outliers`: the reliability issue's two goals.

memory: `fgloc track` over a short and a long simulated TrackIO log, each in its own process,
and the peak resident set of each; the goal is a long/short ratio of at most 1.10.

outliers: the same scenarios once with the radio profile's own outliers and once with a share
of gross outliers (+3..20 m by default), online and batch; the goal is online static and hop2
medians within 1.2 x of the clean run and 90-98 % of truths inside the 95 % ellipse.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from fgloc.bench.harness import Col, table
from fgloc.bench.trackio import CLASSES, MethodStats, _accumulate, _pct, run_method
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import FglocError
from fgloc.eval.metrics import CHI2_95
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.world.radio import RadioProfile, radio_profile

MEMORY_TARGET = 1.10
MEDIAN_TARGET = 1.2
IN95_TARGET = (0.90, 0.98)
FGLOC = [sys.executable, "-m", "fgloc"]

# Runs one command and prints its peak RSS (KiB) and exit code. Linux counts the RSS of the
# process that spawned a child into the child's ru_maxrss (the spawner's memory map is the one
# exec replaces), so a bare Python spawns the measured command, not the bench itself.
_MEASURE = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
    "_, status, usage = os.wait4(p.pid, 0)\n"
    "print(usage.ru_maxrss, os.waitstatus_to_exitcode(status))\n"
)


class BenchError(FglocError):
    """A benchmark's child command failed; the message names it and its last output."""


@dataclass
class MemoryRun:
    """One `fgloc track` run: log length (s), its peak RSS (MiB), seconds to simulate, track."""

    duration_s: float
    peak_rss_mib: float
    sim_s: float
    track_s: float


@dataclass
class MemoryBench:
    short: MemoryRun
    long: MemoryRun

    @property
    def ratio(self) -> float:
        return self.long.peak_rss_mib / self.short.peak_rss_mib


def memory_bench(
    durations_s: tuple[float, float],
    seed: int = 7,
    work_dir: Path | None = None,
    log: Callable[[str], None] = print,
) -> MemoryBench:
    """Simulate a log of each duration (`fgloc simulate trackio`, radio 'typical') and track
    it with `fgloc track` in a child process; logs go to `work_dir` (a temporary folder)."""
    with tempfile.TemporaryDirectory(prefix="fgloc-mem-", dir=work_dir) as tmp:
        runs = [_memory_run(d, seed, Path(tmp) / f"{d:g}s", log) for d in durations_s]
    return MemoryBench(*runs)


def _memory_run(
    duration_s: float, seed: int, folder: Path, log: Callable[[str], None]
) -> MemoryRun:
    start = time.perf_counter()
    sim = [*FGLOC, "simulate", "trackio", "--out", str(folder / "sim")]
    _run(sim + ["--seed", str(seed), "--duration", str(duration_s)], folder / "simulate.err")
    sim_s = time.perf_counter() - start
    log(f"  simulated {duration_s:g} s in {sim_s:.1f} s; tracking")
    track = [*FGLOC, "track", str(folder / "sim" / "log.jsonl"), "--out", str(folder / "track")]
    start = time.perf_counter()
    peak_kib = _run(track, folder / "track.err")
    run = MemoryRun(duration_s, peak_kib / 1024.0, sim_s, time.perf_counter() - start)
    log(f"  tracked {duration_s:g} s in {run.track_s:.1f} s, peak {run.peak_rss_mib:.1f} MiB")
    return run


def _run(cmd: list[str], err_path: Path) -> int:
    """Run `cmd` (stderr to `err_path`) and return its peak RSS in KiB; BenchError if it fails."""
    err_path.parent.mkdir(parents=True, exist_ok=True)
    with err_path.open("w") as err:
        done = subprocess.run(
            [sys.executable, "-c", _MEASURE, *cmd], stdout=subprocess.PIPE, stderr=err, text=True
        )
    peak_kib, code = (int(v) for v in done.stdout.split())
    if code or done.returncode:
        tail = err_path.read_text().strip().splitlines()[-3:]
        raise BenchError(f"{' '.join(cmd[2:])} exited with {code}: {' | '.join(tail)}")
    return peak_kib


def format_memory(b: MemoryBench) -> str:
    """The table of the memory bench and its verdict against `MEMORY_TARGET`."""
    columns = [
        Col("log", 8, lambda v: f"{v:.4g} m"),
        Col("peak RSS MiB", 14, ".1f"),
        Col("track s", 9, ".1f"),
        Col("simulate s", 12, ".1f"),
    ]
    lines = [[r.duration_s / 60, r.peak_rss_mib, r.track_s, r.sim_s] for r in (b.short, b.long)]
    verdict = "ok" if b.ratio <= MEMORY_TARGET else "ABOVE TARGET"
    return table(
        columns,
        lines,
        title=["peak RSS of `fgloc track` (its own process)"],
        notes=[f"ratio long/short {b.ratio:.3f} (target <= {MEMORY_TARGET:.2f}): {verdict}"],
    )


class GrossOutlierScenario(TrackioScenario):
    """The testbed with the range of the outliers' excess (m) overridden as well: the
    simulator asks the scenario for its radio profile, so no simulator change is needed."""

    outlier_min_m: float | None = Field(None, ge=0)
    outlier_max_m: float | None = Field(None, ge=0)

    def radio_profile(self) -> RadioProfile:
        profile = super().radio_profile()
        lo = profile.outlier_min_m if self.outlier_min_m is None else self.outlier_min_m
        hi = profile.outlier_max_m if self.outlier_max_m is None else self.outlier_max_m
        return dataclasses.replace(profile, outlier_min_m=lo, outlier_max_m=hi)


@dataclass
class OutlierRow:
    """One class of node: median horizontal error (m) clean and with outliers, online and
    batch, and the online share of truths inside the 95 % ellipse with outliers."""

    cls: str
    online_clean: float
    online_outliers: float
    batch_clean: float
    batch_outliers: float
    in95_online_outliers: float

    @property
    def online_ratio(self) -> float:
        return self.online_outliers / self.online_clean

    @property
    def batch_ratio(self) -> float:
        return self.batch_outliers / self.batch_clean


@dataclass
class OutlierBench:
    rows: list[OutlierRow]
    seeds: list[int]
    duration_s: float
    radio: str
    share: float
    outlier_m: tuple[float, float]


RUNS = ("online-clean", "online-outliers", "batch-clean", "batch-outliers")
METHOD = {"online": "fgloc-online", "batch": "fgloc-batch"}


def outlier_bench(
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    radio: str = "typical",
    share: float = 0.05,
    outlier_m: tuple[float, float] = (3.0, 20.0),
    log: Callable[[str], None] = print,
) -> OutlierBench:
    """Online and batch over each seed's scenario with the profile's outliers ('clean') and
    with `share` of ranges `outlier_m` too long ('outliers'; the simulator halves the share
    on the UAV-beacon links). The two runs share the layout and paths, not every draw."""
    radio_profile(radio)  # an unknown name is a ConfigError, not a validation traceback
    stats = {name: MethodStats(method=name, radio=radio) for name in RUNS}
    for seed in seeds:
        for kind, extra in (("clean", {}), ("outliers", _gross(share, outlier_m))):
            options = {"seed": seed, "duration_s": duration_s, "radio": radio, **extra}
            sc = GrossOutlierScenario.model_validate(options)
            _score_both(stats, kind, sc, config, log)
    rows = [_outlier_row(c, stats) for c in CLASSES if stats["online-clean"].errors[c]]
    return OutlierBench(rows, list(seeds), duration_s, radio, share, outlier_m)


def _gross(share: float, outlier_m: tuple[float, float]) -> dict[str, float]:
    return {"outlier_prob": share, "outlier_min_m": outlier_m[0], "outlier_max_m": outlier_m[1]}


def _score_both(
    stats: dict[str, MethodStats],
    kind: str,
    sc: TrackioScenario,
    config: EstimatorConfig,
    log: Callable[[str], None],
) -> None:
    """Online and batch over one scenario, pooled into `stats` per class (bench.py's way)."""
    sim = simulate_trackio(sc)
    span = (sc.t0_s, sc.t0_s + sc.duration_s)
    for short, method in METHOD.items():
        run = run_method(method, sim.records, config)
        _accumulate(stats[f"{short}-{kind}"], run, sim.truth, span)
        log(f"  seed {sc.seed} {kind:<9}{method:<14}{run.wall_s:7.2f} s")


def _outlier_row(cls: str, stats: dict[str, MethodStats]) -> OutlierRow:
    med = {k: _median(s.errors[cls]) for k, s in stats.items()}
    nees = np.concatenate(stats["online-outliers"].nees_h[cls] or [np.zeros(0)])
    in95 = float(np.mean(nees <= CHI2_95[2])) if len(nees) else float("nan")
    return OutlierRow(
        cls,
        med["online-clean"],
        med["online-outliers"],
        med["batch-clean"],
        med["batch-outliers"],
        in95,
    )


def _median(arrays: list[np.ndarray]) -> float:
    return float(np.median(np.concatenate(arrays))) if arrays else float("nan")


def format_outliers(b: OutlierBench) -> str:
    """The table of the outlier bench: medians, ratios and in95 per class, with the targets."""
    lo, hi = b.outlier_m
    columns = [
        Col("class", 9, align="<"),
        Col("onl clean", 10, ".3f"),
        Col("onl outl", 10, ".3f"),
        Col("ratio", 7, ".2f"),
        Col("bat clean", 10, ".3f"),
        Col("bat outl", 10, ".3f"),
        Col("ratio", 7, ".2f"),
        Col("in95 onl outl", 15),
    ]
    lines = [
        [
            r.cls,
            r.online_clean,
            r.online_outliers,
            r.online_ratio,
            r.batch_clean,
            r.batch_outliers,
            r.batch_ratio,
            _pct(r.in95_online_outliers),
        ]
        for r in b.rows
    ]
    title = [
        f"seeds {b.seeds[0]}-{b.seeds[-1]}, {b.duration_s:g} s, radio '{b.radio}': clean (its own "
        f"outliers) vs {100 * b.share:g} % outliers of +{lo:g}..{hi:g} m",
        "median horizontal error (m) per class; in95: share of truths inside the 95 % ellipse",
    ]
    notes = [
        f"targets: online static and hop2 ratio <= {MEDIAN_TARGET:g}; in95 "
        f"{100 * IN95_TARGET[0]:.0f}-{100 * IN95_TARGET[1]:.0f} %"
    ]
    return table(columns, lines, title=title, notes=notes)
