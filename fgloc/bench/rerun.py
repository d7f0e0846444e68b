"""`fgloc bench rerun`: how compact fgloc's Rerun recordings are and how fast the viewer opens
them, the v2 view (rows sent as columns, `fgloc.viz.columns`) beside the row-by-row baseline
it replaced (`fgloc.bench.baselines.rerun_rows`), in one run.

Recordings:

- `demo`: the simulated testbed tracked online for `demo_s` (what `fgloc demo` writes);
- `batch`: the testbed simulated for `batch_minutes` and smoothed offline (`fgloc smooth`);
- `long`: `hours` of a batch recording's rows (every node's estimate and covariance at the
  testbed's 6 Hz, and its truth), from a synthetic walk: smoothing hours of log is `bench
  chunks`' business, this measures the recording and the viewer.

Each row: the seconds to write it, its size, `rerun rrd stats`' effective chunks against its
theoretical lower bound and whether it calls the file unoptimised, and the seconds Rerun's
headless viewer takes to open it and paint the 3-D view at its end.
"""

from __future__ import annotations

import re
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgloc.bench.baselines.rerun_rows import RowsVisualiser
from fgloc.bench.harness import Col, table
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Truth
from fgloc.core.results import RoundResult
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import run_batch, run_online
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.viz.base import Vec3, Visualiser
from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser, _rerun_executable
from fgloc.viz.snapshot import HeadlessViewer

ROUND_S = 1 / 6
LONG_NODES = 13
RECORDERS = ("v2 columns", "baseline rows")


@dataclass
class RecordingRow:
    recording: str
    recorder: str
    write_s: float
    size_mb: float
    chunks: int
    lower_bound: int
    unoptimized: bool
    open_s: float


def rerun_bench(
    config: EstimatorConfig,
    demo_s: float = 120.0,
    batch_minutes: float = 10.0,
    hours: float = 2.0,
    seed: int = 1,
    echo: Callable[[str], None] = print,
) -> list[RecordingRow]:
    """Each recording's rounds computed once, then written by each recorder: `write_s` is
    the recorder's own time."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, session in _sessions(config, demo_s, batch_minutes, hours, seed, echo):
            for recorder in RECORDERS:
                path = Path(tmp) / f"{recorder.split()[0]}.rrd"
                echo(f"{name}: {recorder} ...")
                start = time.perf_counter()
                session.replay(_recorder(recorder, path))
                write_s = time.perf_counter() - start
                chunks, bound, unoptimized = rrd_stats(path)
                size_mb = path.stat().st_size / 1e6
                open_s = open_seconds(path, session.end_s)
                rows.append(
                    RecordingRow(
                        name, recorder, write_s, size_mb, chunks, bound, unoptimized, open_s
                    )
                )
                path.unlink()
    return rows


@dataclass
class Session:
    """What a run showed its visualiser: the anchors, the truth, every round."""

    anchors: dict[str, Vec3] = field(default_factory=dict)
    truth: list[Truth] = field(default_factory=list)
    rounds: list[RoundResult] = field(default_factory=list)

    @property
    def end_s(self) -> float:
        return self.rounds[-1].t if self.rounds else 0.0

    # the Visualiser interface, to capture a run
    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        self.anchors, self.truth = dict(anchors), list(truth)

    def update(self, result: RoundResult) -> None:
        self.rounds.append(result)

    def finish(self) -> None:
        return None

    def close(self) -> None:
        return None

    def replay(self, viz: Visualiser) -> None:
        viz.setup(self.anchors, self.truth)
        for rnd in self.rounds:
            viz.update(rnd)
        viz.finish()
        viz.close()


def _recorder(recorder: str, path: Path) -> Visualiser:
    if recorder == RECORDERS[0]:
        return RerunVisualiser(RerunTarget("save", path=str(path)))
    return RowsVisualiser(str(path))


def _sessions(
    config: EstimatorConfig,
    demo_s: float,
    batch_minutes: float,
    hours: float,
    seed: int,
    echo: Callable[[str], None],
) -> Iterator[tuple[str, Session]]:
    if demo_s > 0:
        echo(f"tracking the testbed online for {demo_s:g} s ...")
        demo = simulate_trackio(TrackioScenario(seed=seed, duration_s=demo_s))
        session = Session()
        run_online(demo.records, config, ReadReport(), None, session, demo.truth)
        yield f"demo {demo_s:g} s online", session
    if batch_minutes > 0:
        echo(f"smoothing {batch_minutes:g} min of the testbed ...")
        batch = simulate_trackio(TrackioScenario(seed=seed, duration_s=60 * batch_minutes))
        session = Session()
        run_batch(batch.records, config, ReadReport(), None, session, batch.truth, False)
        yield f"batch {batch_minutes:g} min", session
    if hours > 0:
        truth = list(_walk(hours, seed))
        anchors = {"beacon1": (0.0, -20.0, 0.0), "beacon2": (40.0, -20.0, 0.0)}
        yield f"long {hours:g} h batch rows", Session(anchors, truth, list(_rounds(truth)))


def _walk(hours: float, seed: int) -> Iterator[Truth]:
    """Every node walking at about 1 m/s inside the testbed's 40 x 20 m, at 6 Hz."""
    rng = np.random.default_rng(seed)
    p = rng.uniform((0, 0, 1), (40, 20, 1), size=(LONG_NODES, 3))
    heading = rng.uniform(0, 2 * np.pi, LONG_NODES)
    for k in range(int(3600 * hours / ROUND_S)):
        heading += rng.normal(0, 0.2, LONG_NODES)
        p[:, 0] = np.clip(p[:, 0] + ROUND_S * np.cos(heading), 0, 40)
        p[:, 1] = np.clip(p[:, 1] + ROUND_S * np.sin(heading), 0, 20)
        for i in range(LONG_NODES):
            yield Truth(k * ROUND_S, f"n{i}", (float(p[i, 0]), float(p[i, 1]), float(p[i, 2])))


def _rounds(truth: list[Truth]) -> Iterator[RoundResult]:
    """A batch recording's rounds: each node's estimate near its truth, with a covariance."""
    rng = np.random.default_rng(0)
    cov = ((0.09, 0.01, 0.0), (0.01, 0.09, 0.0), (0.0, 0.0, 0.04))
    for k in range(0, len(truth), LONG_NODES):
        block = truth[k : k + LONG_NODES]
        noise = rng.normal(0, 0.3, (len(block), 3))
        estimates = [
            Estimate(rec.t, rec.id, tuple(float(v) for v in np.add(rec.xyz, e)), cov)  # type: ignore[arg-type]
            for rec, e in zip(block, noise, strict=True)
        ]
        yield RoundResult(block[0].t, estimates)


def rrd_stats(path: Path) -> tuple[int, int, bool]:
    """`rerun rrd stats`: effective chunks, their theoretical lower bound, and whether it
    calls the recording unoptimised."""
    out = subprocess.run(
        [_rerun_executable(), "rrd", "stats", str(path)],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    text = out.stdout + out.stderr
    # the counts group their thousands with a (narrow, no-break) space
    bound = re.search(r"theoretical lower bound:([^a-z]*)chunks", text)
    effective = re.search(r"effective:([^a-z(]*)chunks", text)
    if bound is None or effective is None:
        raise RuntimeError(f"rerun rrd stats printed no chunk counts: {text[-300:]}")
    return (
        int(re.sub(r"\D", "", effective.group(1))),
        int(re.sub(r"\D", "", bound.group(1))),
        "unoptimized" in text,
    )


def open_seconds(path: Path, at_s: float) -> float:
    """Seconds from asking Rerun's headless viewer to open `path` to its settled picture of
    the whole viewer at `at_s` (its start not counted)."""
    with HeadlessViewer(size=(1280, 800)) as viewer:
        start = time.perf_counter()
        timeline = viewer.open(path)
        viewer.seek(timeline.name, min(at_s, timeline.end_s))
        viewer.screenshot()
        return time.perf_counter() - start


def format_rerun(rows: list[RecordingRow]) -> str:
    columns = [
        Col("recording", 26, align="<"),
        Col("recorder", 14, align="<", before=" "),
        Col("write s", 8, ".1f", before=" "),
        Col("MB", 7, ".1f", before=" "),
        Col("chunks", 7, before=" "),
        Col("bound", 6, before=" "),
        Col("excess", 7, lambda v: f"{v:.1f}x", before=" "),
        Col("unoptimized", 12, before=" "),
        Col("open s", 7, ".1f", before=" "),
    ]
    lines = [
        [
            r.recording,
            r.recorder,
            r.write_s,
            r.size_mb,
            r.chunks,
            r.lower_bound,
            r.chunks / max(r.lower_bound, 1),
            "yes" if r.unoptimized else "no",
            r.open_s,
        ]
        for r in rows
    ]
    return table(columns, lines)
