"""Extreme-values fuzzing of the whole `track` path: one number of one line of a short real
log set to an extreme finite value, then the reader, the online tracker (and, for some, the
batch smoother) run on it, as `fgloc track` does.

The inputs: every numeric field of one line of each record type (its first and last number,
for a vector or a matrix) with each value of `EXTREMES` (1e300, 1e200, a uint32 millimetre
glitch of 4.3e6, 1e20, 0, the smallest subnormal, huge integers, values at the edge of the
reader's bands...), on a 5 s simulated TrackIO log (with one line of each record type it does
not write added) and a 3 s PnPLoc log: about 1,070, of which a run takes a seeded sample.
Every run also takes the time jumps (`TIME_JUMPS`, about 20): one line mid-log (or the last)
at t = +-1e12 s, the log's accepted edge, and the times from mid-log on moved by +-1e9 s, to
1e12 s, back by 1,000 s, or to 1e12 s for a few lines and back: a value of a time sizes
nothing (no grid, no loop over the seconds of a gap). An input passes when nothing but
fgloc's typed errors is raised, the reader is total (the checks of `fgloc.bench.fuzz`: lenient and
strict agree), every line of `estimates.jsonl` and `status.json` is strict JSON (no NaN, no
Infinity), and the run's peak memory is within `MAX_MEMORY_RATIO` of the clean log's.

Memory is the peak resident set (`ru_maxrss`) of a fresh child process per batch of inputs,
against a child that runs the clean log (online, batch, online): GTSAM's C++ allocates outside
Python's view, so tracemalloc would miss it, and a fresh process gives each batch the same
start. A batch's peak bounds the peak of every input in it. Inputs whose one bad line is the
mutated one feed the estimator the same records (the log without that line), so the estimator
runs once per such line: the counts say how many inputs and how many estimator runs there
were.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import multiprocessing
import random
import resource
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from fgloc.bench.fuzz import TARGETS, check_input
from fgloc.io.logformat import ReadReport, iter_records

EXTREMES: tuple[float | int, ...] = (
    1e300, -1e300, 1e200, 4294967.295, 1e20, 0, 5e-324, 2**64, -(2**63),
    9999.0, -9999.0, 1e-4, 99999.0,
)  # fmt: skip
MAX_MEMORY_RATIO = 2.0
DEFAULT_INPUTS = 400  # a seeded sample of the about 1,070 there are: a few minutes
KEEP_FAILURES = 5
BATCH_EVERY = 8  # one estimator run in this many also runs the batch smoother
JUMP_LINES = 20  # a jump there and back: this many lines at the far time
# (where, how): "line" sets the time of one line (mid-log, or the log's last) to the value;
# "from" adds it to every time from mid-log on; "there" moves `JUMP_LINES` lines from mid-log
# by it, the log going on as before after them; a value None moves them to 1e12 s
TIME_JUMPS: tuple[tuple[str, float | None], ...] = (
    ("line", 1e12), ("line", -1e12), ("line", 999_999_999_999.999), ("last", 1e12),
    ("from", 1e9), ("from", -1e9), ("from", -1000.0), ("from", None), ("there", None),
    ("there", 1e9),
)  # fmt: skip
TIME_EDGE_S = 1e12


# ---------------------------------------------------------------------------------------------
# the logs and their slots: (line index, path of one number in its JSON object)

Path_ = tuple[str | int, ...]

_EXTRA_LINES = (  # the record types the TrackIO simulator does not write, on its nodes, at 2 s
    {"type": "peer", "t": 2.0, "a": "w1", "b": "s1", "range": 5.0, "azimuth": 0.3,
     "elevation": -0.1, "sigma_range": 0.1, "sigma_angle": 0.05, "rx_dbm": -77.0},
    {"type": "attitude", "t": 2.0, "id": "uav", "roll": 0.01, "pitch": -0.02, "yaw": 1.5,
     "sigma": 0.01},
    {"type": "odometry", "t0": 1.8, "t": 2.0, "id": "w1", "delta": [0.2, 0.0, 0.0],
     "dyaw": 0.1, "sigma": [0.05, 0.05, 0.1], "sigma_yaw": 0.01},
    {"type": "tdoa", "t": 2.0, "tag": "w2", "a": "beacon1", "b": "beacon2", "tdoa": 1.25,
     "sigma": 0.1},
    {"type": "twr_overheard", "t": 2.0, "tag": "w2", "a": "beacon1", "b": "beacon2",
     "ra": 1e-3, "da": 2e-4, "rb": 1.1e-3, "db": 3e-4, "rt1": 5e-4, "rt2": 6e-4,
     "rx_dbm": -88.0},
    {"type": "camera_track", "t": 2.0, "camera": "cam1", "track": "17",
     "xyz": [4.2, 3.1, 1.7], "sigma": 0.08},
    {"type": "truth", "t": 2.0, "id": "w1", "xyz": [1.0, 1.0, 7.6], "yaw": 0.3},
    {"type": "estimate", "t": 2.0, "id": "w1", "xyz": [1.0, 1.1, 7.6],
     "cov": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "vel": [0.1, 0.0, 0.0]},
)  # fmt: skip
_UNTIMED_LINES = (
    {"type": "region", "polygon": [[-60, -60], [60, -60], [60, 60], [-60, 60]],
     "z_min": -5.0, "z_max": 50.0, "inside": True},
    {"type": "candidate", "a": "w1", "b": "s1", "range_est": 10.0},
)  # fmt: skip


LOGS = ("trackio", "pnploc")


@cache
def base_log(name: str) -> tuple[bytes, ...]:
    """A clean log, as lines: `trackio` (5 s, every record type) or `pnploc` (3 s)."""
    from fgloc.io.logformat import record_line
    from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio

    if name == "pnploc":
        pnp = simulate_pnploc(PnplocScenario(seed=1, duration_s=3.0))
        return tuple(record_line(r).encode().rstrip(b"\n") for r in pnp.overheard)
    sim = simulate_trackio(TrackioScenario(seed=1, duration_s=5.0))
    lines = [record_line(r).encode().rstrip(b"\n") for r in sim.records]
    untimed = [json.dumps(obj).encode() for obj in _UNTIMED_LINES]
    at = next(i for i, line in enumerate(lines) if b'"t":' in line)
    after = next(i for i, line in enumerate(lines) if _time_of(line) >= 2.0)
    extra = [json.dumps(obj).encode() for obj in _EXTRA_LINES]
    return (*lines[:at], *untimed, *lines[at:after], *extra, *lines[after:])


def _time_of(line: bytes) -> float:
    t = json.loads(line).get("t")
    return float(t) if isinstance(t, int | float) else -math.inf


def numeric_paths(obj: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every number in a decoded JSON value, as the path of keys and indices to it."""
    if isinstance(obj, bool):
        return []
    if isinstance(obj, int | float):
        return [prefix]
    if isinstance(obj, dict):
        return [p for k, v in obj.items() if k != "type" for p in numeric_paths(v, (*prefix, k))]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in numeric_paths(v, (*prefix, i))]
    return []


def slots(lines: Sequence[bytes], rng: random.Random) -> list[tuple[int, Path_]]:
    """One line of each record type in the log (chosen by `rng`), and one range of a node
    that is still entering (between two nodes that are not anchors, in its first aperture:
    its value sizes the entry's grid search), with every numeric field in it: the field's
    number, or the first and the last of its numbers (a position's x and z, a covariance's
    first and last diagonal entry, a polygon's first and last coordinate)."""
    objs = [json.loads(line) for line in lines]
    anchors = {o["id"] for o in objs if o["type"] == "anchor"}
    by_type: dict[str, list[int]] = {}
    for i, obj in enumerate(objs):
        by_type.setdefault(obj["type"], []).append(i)
    entering = [
        i
        for i in by_type.get("range", [])
        if 1.0 <= objs[i]["t"] <= 2.5 and not {objs[i]["a"], objs[i]["b"]} & anchors
    ]
    chosen = [rng.choice(by_type[kind]) for kind in sorted(by_type)]
    chosen += [rng.choice(entering)] if entering else []
    out = []
    for i in chosen:
        by_field: dict[str | int, list[Path_]] = {}
        for path in numeric_paths(objs[i]):
            by_field.setdefault(path[0], []).append(path)
        for paths in by_field.values():
            out += [(i, path) for path in dict.fromkeys((paths[0], paths[-1]))]
    return out


def with_value(line: bytes, path: Path_, value: float | int) -> bytes:
    """The line with the number at `path` replaced by `value`."""
    obj = json.loads(line)
    node = obj
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return json.dumps(obj, separators=(",", ":")).encode()


def _shifted(line: bytes, dt: float | None, to: float) -> bytes:
    """The line with its times (`t`, an odometry's `t0`) moved by `dt`, or (None) so that
    `t` lands on `to`; an untimed line as it is."""
    obj = json.loads(line)
    t = obj.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool):
        return line
    move = to - float(t) if dt is None else dt
    for key in ("t", "t0"):
        if isinstance(obj.get(key), int | float):
            obj[key] = float(obj[key]) + move
    return json.dumps(obj, separators=(",", ":")).encode()


def with_time_jump(
    lines: Sequence[bytes], where: str, value: float | None
) -> tuple[int, tuple[bytes, ...]]:
    """The log with one of `TIME_JUMPS` in it, and the index of its first changed line."""
    timed = [i for i, line in enumerate(lines) if math.isfinite(_time_of(line))]
    mid = timed[len(timed) // 2]
    if where in ("line", "last"):
        i = mid if where == "line" else timed[-1]
        assert value is not None
        return i, (*lines[:i], _shifted(lines[i], None, value), *lines[i + 1 :])
    stop = len(lines) if where == "from" else min(mid + JUMP_LINES, len(lines))
    # to the edge: the last moved line just inside it
    last_t = max(_time_of(line) for line in lines[mid:stop])
    dt = TIME_EDGE_S - 1.0 - last_t if value is None else value
    moved = [_shifted(line, dt, 0.0) for line in lines[mid:stop]]
    return mid, (*lines[:mid], *moved, *lines[stop:])


# ---------------------------------------------------------------------------------------------
# one estimator run, in a child process


@dataclass
class RunOutcome:
    """What one run of the track path on one log gave."""

    untyped: str | None = None  # the traceback of an exception that is not fgloc's own
    typed: str | None = None  # the message of a typed error that stopped the run
    invalid_json: int = 0  # lines of estimates.jsonl / status.json that are not strict JSON
    estimates: int = 0
    seconds: float = 0.0
    max_rss_kb: int = 0  # the process's peak so far, after this run


def _strict_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _invalid_lines(path: Path, whole: bool = False) -> int:
    if not path.exists():
        return 0
    texts = [path.read_text()] if whole else path.read_text().splitlines()
    bad = 0
    for text in texts:
        try:
            json.loads(text, parse_constant=_strict_constant)
        except ValueError:
            bad += 1
    return bad


def run_track(lines: Sequence[bytes], batch: bool) -> RunOutcome:
    """The reader and the online tracker (or the batch smoother) on `lines`, as `fgloc track`
    (`fgloc smooth`) runs them, with the outputs checked."""
    from fgloc.core.config import load_config
    from fgloc.core.errors import FglocError
    from fgloc.pipeline.loop import run_batch, run_online

    out = RunOutcome()
    cfg = load_config()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fgloc-extreme-") as tmp:
        out_dir = Path(tmp)
        try:
            report = ReadReport("<extreme>")
            records = iter_records(list(lines), report, limits=cfg.limits)
            run = run_batch if batch else run_online
            kwargs: dict[str, Any] = {"progress": False} if batch else {}
            out.estimates = run(records, cfg, report, out_dir=out_dir, **kwargs).n_estimates
        except FglocError as err:
            out.typed = f"{type(err).__name__}: {err}"
        except Exception:
            out.untyped = traceback.format_exc()
        out.invalid_json = _invalid_lines(out_dir / "estimates.jsonl")
        out.invalid_json += _invalid_lines(out_dir / "status.json", whole=True)
    out.seconds = time.perf_counter() - start
    out.max_rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return out


def _run_jobs(jobs: list[tuple[tuple[bytes, ...], bool]]) -> list[RunOutcome]:
    return [run_track(lines, batch) for lines, batch in jobs]


# ---------------------------------------------------------------------------------------------
# the run


@dataclass
class ExtremeFailure:
    log: str
    line: int
    path: Path_
    value: float | int
    kind: str
    detail: str

    def describe(self) -> str:
        where = f"{self.log} line {self.line + 1} {'.'.join(map(str, self.path))} = {self.value!r}"
        if self.path and self.path[0] == "time jump":
            where = f"{self.log} line {self.line + 1}: time jump {self.path[1]} {self.value!r}"
        return f"{where}: {self.kind}\n  " + self.detail.strip().replace("\n", "\n  ")


@dataclass
class ExtremeReport:
    """What the extreme-values fuzz fed the track path and what came back."""

    seed: int
    inputs: int = 0
    time_inputs: int = 0  # of them, logs with a time jump (`TIME_JUMPS`)
    rejected: int = 0  # inputs whose mutated line the reader skipped (by reason below)
    estimator_runs: int = 0
    batch_runs: int = 0
    untyped: int = 0  # reader or estimator: exceptions that are not fgloc's typed errors
    invariant: int = 0  # the reader's lenient/strict agreement broken
    invalid_json: int = 0  # runs whose outputs hold a line that is not strict JSON
    typed_stops: int = 0
    clean_rss_mb: dict[str, float] = field(default_factory=dict)
    max_memory_ratio: float = 0.0
    seconds: float = 0.0
    by_reason: Counter[str] = field(default_factory=Counter)
    failures: list[ExtremeFailure] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not (self.untyped or self.invariant or self.invalid_json) and (
            self.max_memory_ratio <= MAX_MEMORY_RATIO
        )

    def summary(self) -> str:
        clean = ", ".join(f"{k} {v:.0f} MB" for k, v in sorted(self.clean_rss_mb.items()))
        rows = [
            f"fuzz extreme values (seed {self.seed}): {self.inputs} inputs "
            f"({self.time_inputs} time jumps), {self.rejected} "
            f"rejected by the reader; {self.estimator_runs} estimator runs "
            f"({self.batch_runs} batch)",
            f"  untyped exceptions: {self.untyped}, broken reader invariants: {self.invariant}, "
            f"runs with invalid JSON out: {self.invalid_json}, typed stops: {self.typed_stops}",
            f"  peak memory: at most {self.max_memory_ratio:.2f}x the clean run's ({clean}; "
            f"goal <= {MAX_MEMORY_RATIO:g}x); {self.seconds:.0f} s",
        ]
        rows += [f"  {n:5d} x {reason}" for reason, n in self.by_reason.most_common(12)]
        rows += [f.describe() for f in self.failures]
        return "\n".join(rows)

    def fail(self, failure: ExtremeFailure) -> None:
        if len(self.failures) < KEEP_FAILURES:
            self.failures.append(failure)


@dataclass
class _Input:
    log: str
    line: int
    path: Path_
    value: float | int
    data: tuple[bytes, ...]
    key: tuple[Any, ...]  # inputs with one key give the estimator the same records


def _inputs(
    rng: random.Random, n_inputs: int | None, logs: Sequence[str], time_jumps: bool
) -> list[_Input]:
    out = []
    for log in logs:
        lines = base_log(log)
        for i, path in slots(lines, rng):
            for value in EXTREMES:
                data = (*lines[:i], with_value(lines[i], path, value), *lines[i + 1 :])
                out.append(_Input(log, i, path, value, data, (log, i, path, value)))
    if n_inputs is not None and n_inputs < len(out):
        out = rng.sample(out, n_inputs)
    return out + (_time_inputs(logs) if time_jumps else [])


def _time_inputs(logs: Sequence[str]) -> list[_Input]:
    """Every log with each of `TIME_JUMPS` (not sampled: each run has them all)."""
    out = []
    for log in logs:
        for where, value in TIME_JUMPS:
            i, data = with_time_jump(base_log(log), where, value)
            shown = TIME_EDGE_S if value is None else value
            key = (log, "time jump", where, value)
            out.append(_Input(log, i, ("time jump", where), shown, data, key))
    return out


def _check_reader(inp: _Input, report: ExtremeReport) -> None:
    """The reader, lenient and strict, on the mutated line and its neighbours (`fgloc.bench.fuzz`'s
    checks); then lenient on the whole log: an input whose one bad line is the mutated one
    gives the estimator the log without that line, and shares its run with the others."""
    window = inp.data[max(inp.line - 8, 0) : inp.line + 8]
    _, problems = check_input("fgloc-jsonl", TARGETS["fgloc-jsonl"], b"\n".join(window))
    for problem in problems:
        report.untyped += problem.kind == "untyped exception"
        report.invariant += problem.kind != "untyped exception"
        failure = ExtremeFailure(*_where(inp), "reader " + problem.kind, problem.detail)
        report.fail(failure)
    read = ReadReport("<extreme>")
    for _ in iter_records(inp.data, read):
        pass
    if read.bad:
        report.rejected += 1
        report.by_reason.update(read.by_reason)
    if read.bad == 1 and read.first_bad[0].line_no == inp.line + 1:
        inp.key = (inp.log, inp.line, "rejected")


def _where(inp: _Input) -> tuple[str, int, Path_, float | int]:
    return inp.log, inp.line, inp.path, inp.value


def fuzz_extreme(
    n_inputs: int | None = DEFAULT_INPUTS,
    seed: int = 0,
    batch_size: int = 16,
    log: Callable[[str], None] | None = None,
    logs: Sequence[str] = LOGS,
    time_jumps: bool = True,
) -> ExtremeReport:
    """Run the extreme-values fuzz on a seeded sample of `n_inputs` (None: every input),
    and (`time_jumps`) every log with each time jump; `ExtremeReport.summary()` is the text
    to print, `passed` the verdict."""
    rng, report = random.Random(seed), ExtremeReport(seed)
    started = time.perf_counter()
    inputs = _inputs(rng, n_inputs, logs, time_jumps)
    report.inputs = len(inputs)
    report.time_inputs = sum(inp.path[:1] == ("time jump",) for inp in inputs)
    for inp in inputs:
        _check_reader(inp, report)
    runs: dict[tuple[Any, ...], list[_Input]] = {}
    for inp in inputs:
        runs.setdefault(inp.key, []).append(inp)
    jobs = [(group[0], n % BATCH_EVERY == BATCH_EVERY - 1) for n, group in enumerate(runs.values())]
    report.estimator_runs, report.batch_runs = len(jobs), sum(b for _, b in jobs)
    ctx = multiprocessing.get_context("spawn")
    clean = _clean_jobs(jobs)
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx, max_tasks_per_child=1) as pool:
        for name, clean_jobs in clean.items():
            outcomes = pool.submit(_run_jobs, clean_jobs).result()
            report.clean_rss_mb[name] = max(o.max_rss_kb for o in outcomes) / 1024
        for start in range(0, len(jobs), batch_size):
            chunk = jobs[start : start + batch_size]
            outcomes = pool.submit(_run_jobs, [(i.data, b) for i, b in chunk]).result()
            for (inp, _), outcome in zip(chunk, outcomes, strict=True):
                _account(inp, outcome, runs[inp.key], report)
            if log is not None:
                log(f"  {start + len(chunk)} of {len(jobs)} estimator runs")
    report.seconds = time.perf_counter() - started
    return report


def _clean_jobs(jobs: list[tuple[_Input, bool]]) -> dict[str, list[tuple[tuple[bytes, ...], bool]]]:
    """Per log: the clean log online, batch and online again (the peak settles by then)."""
    names = dict.fromkeys(inp.log for inp, _ in jobs)
    return {name: [(base_log(name), b) for b in (False, True, False)] for name in names}


def _account(inp: _Input, outcome: RunOutcome, group: list[_Input], report: ExtremeReport) -> None:
    where = _where(inp)
    if outcome.untyped is not None:
        report.untyped += len(group)
        report.fail(ExtremeFailure(*where, "untyped exception", outcome.untyped))
    if outcome.typed is not None:
        report.typed_stops += len(group)
    if outcome.invalid_json:
        report.invalid_json += len(group)
        report.fail(ExtremeFailure(*where, "invalid JSON out", f"{outcome.invalid_json} lines"))
    clean = report.clean_rss_mb.get(inp.log, 0.0)
    if clean > 0:
        ratio = outcome.max_rss_kb / 1024 / clean
        report.max_memory_ratio = max(report.max_memory_ratio, ratio)
        if ratio > MAX_MEMORY_RATIO:
            report.fail(ExtremeFailure(*where, "memory", f"{ratio:.2f}x the clean run's"))
