"""Fuzz harness of the log readers: real log lines, mutated, through every registered reader in
lenient and strict mode, checking that the readers are total.

A reader passes an input when, lenient, it raises nothing at all and accounts for every line
(`records + bad + blank == lines`, and for plain line-based input `records + bad` equals the
non-blank lines counted here independently); and, strict, it raises nothing but its typed error,
exactly when the lenient run found a bad line. Anything else is an untyped exception or a broken
invariant, and the first few are kept with the input and the traceback.

Each input is a window of 1 to 8 consecutive real lines with exactly one line mutated
(`fgloc.bench.fuzz_mutations`: byte flips, deletions, insertions, truncation, random bytes,
non-UTF-8, type swaps, duplicated, dropped, renamed or swapped fields, huge, NaN, infinite and
negative numbers, huge integers, deep nesting, time jumps, overlong lines), sometimes
reshuffled as a window (swapped, duplicated, joined or split lines) or cut as a whole; a
reader's `wrap` can then encode it (the gzip reader compresses it and corrupts the stream).
A new reader (a dataset converter, a device protocol) is one `TARGETS` line, with its own
corpus where its format differs.
"""

from __future__ import annotations

import gzip
import io
import json
import random
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

from fgloc.bench.fuzz_mutations import mutate
from fgloc.core.errors import LogFormatError
from fgloc.io.logformat import ReadReport, iter_records, read_log, record_to_json
from fgloc.io.sources import MAX_LINE_BYTES, iter_stream_lines

SAMPLE_LOG = Path(__file__).resolve().parents[2] / "datasets" / "trackio-sim" / "log.jsonl.gz"
KEEP_FAILURES = 5


def _as_is(rng: random.Random, data: bytes) -> bytes:
    return data


@dataclass(frozen=True)
class Target:
    """A reader under test: `parse(data, strict)` reads all of `data` and returns its report."""

    parse: Callable[[bytes, bool], ReadReport]
    wrap: Callable[[random.Random, bytes], bytes] = _as_is  # a plain log -> this reader's input
    count_lines: Callable[[bytes], int] | None = None  # its non-blank lines, if line-based
    strict_error: type[Exception] = LogFormatError
    corpus: Callable[[], Sequence[bytes]] | None = None  # real lines; default: the fgloc log's


# ---------------------------------------------------------------------------------------------
# the readers of the fgloc log format


def _read_jsonl(data: bytes, strict: bool, gzipped: bool = False) -> ReadReport:
    report = ReadReport("<fuzz>")
    lines = iter_stream_lines(io.BytesIO(data), gzipped=gzipped)
    for _ in iter_records(lines, report, strict=strict):
        pass
    return report


def _read_jsonl_gz(data: bytes, strict: bool) -> ReadReport:
    return _read_jsonl(data, strict, gzipped=True)


def _read_jsonl_text(data: bytes, strict: bool) -> ReadReport:
    """As a caller with text lines does (an `io.StringIO`); bad bytes become lone surrogates."""
    report = ReadReport("<fuzz>")
    text = io.StringIO(data.decode("utf-8", "surrogateescape"))
    for _ in iter_records(text, report, strict=strict):
        pass
    return report


def _blank(text: str, first: bool) -> bool:
    return not (text.removeprefix("\ufeff") if first else text).strip()


def _nonblank_bytes_lines(data: bytes) -> int:
    """Lines cut at b'\\n'; a line that is too long or not UTF-8 is never blank."""
    count = 0
    for i, piece in enumerate(data.split(b"\n")):
        try:
            blank = len(piece) <= MAX_LINE_BYTES and _blank(piece.decode("utf-8"), i == 0)
        except UnicodeDecodeError:
            blank = False
        count += not blank
    return count


def _nonblank_text_lines(data: bytes) -> int:
    pieces = data.decode("utf-8", "surrogateescape").split("\n")
    return sum(len(p) > MAX_LINE_BYTES or not _blank(p, i == 0) for i, p in enumerate(pieces))


def _gzip_and_corrupt(rng: random.Random, data: bytes) -> bytes:
    """The log gzip-compressed, then (mostly) corrupted as a whole file."""
    packed = gzip.compress(data, mtime=0)
    kind = rng.randrange(8)
    cut = rng.randrange(len(packed))
    if kind == 0:
        return packed  # intact
    if kind == 1:
        return packed[:cut] + bytes([packed[cut] ^ rng.randrange(1, 256)]) + packed[cut + 1 :]
    if kind == 2:
        return packed[:cut]  # truncated
    if kind == 3:
        return packed + rng.randbytes(rng.randrange(1, 20))  # trailing garbage
    if kind == 4:
        return packed[:cut] + rng.randbytes(rng.randrange(1, 20)) + packed[cut:]
    if kind == 5:
        return packed[:-8] + rng.randbytes(8)  # CRC and length trailer
    if kind == 6:
        return packed + gzip.compress(data[: len(data) // 2], mtime=0)  # two members
    return packed + b"\0" * rng.randrange(1, 10)  # zero padding, which is valid


TARGETS: dict[str, Target] = {
    "fgloc-jsonl": Target(_read_jsonl, count_lines=_nonblank_bytes_lines),
    "fgloc-jsonl-text": Target(_read_jsonl_text, count_lines=_nonblank_text_lines),
    "fgloc-jsonl.gz": Target(_read_jsonl_gz, wrap=_gzip_and_corrupt),
}


# ---------------------------------------------------------------------------------------------
# the corpus: real lines


@cache
def log_corpus() -> tuple[bytes, ...]:
    """Lines of a real fgloc log: a simulated 30 s TrackIO run, the sample data set, and one
    line of every record type the simulator does not write."""
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio

    sim = simulate_trackio(TrackioScenario(seed=1, duration_s=30))
    records = list(sim.records)
    if SAMPLE_LOG.exists():
        records += read_log(SAMPLE_LOG)[0]
    lines = [json.dumps(record_to_json(r), separators=(",", ":")).encode() for r in records]
    return (*lines, *_ONE_OF_EACH)


_ONE_OF_EACH = (
    b'{"type":"peer","t":1.1,"a":"n1","b":"n2","range":4.0,"azimuth":0.3,"elevation":-0.1,'
    b'"sigma_range":0.1,"sigma_angle":0.05,"rx_dbm":-77.0}',
    b'{"type":"attitude","t":1.3,"id":"n1","roll":0.01,"pitch":-0.02,"yaw":1.5,"sigma":0.01}',
    b'{"type":"odometry","t0":1.0,"t":1.4,"id":"n1","delta":[0.5,0.0,0.0],"dyaw":0.1,'
    b'"sigma":[0.05,0.05,0.1],"sigma_yaw":0.01}',
    b'{"type":"tdoa","t":1.5,"tag":"tag","a":"b1","b":"b2","tdoa":1.25,"sigma":0.1}',
    b'{"type":"twr_overheard","t":1.6,"tag":"tag","a":"b1","b":"b2","ra":1e-3,"da":2e-4,'
    b'"rb":1.1e-3,"db":3e-4,"rt1":5e-4,"rt2":6e-4,"rx_dbm":-88.0}',
    b'{"type":"camera_track","t":1.65,"camera":"cam1","track":"17","xyz":[4.2,3.1,1.7],'
    b'"sigma":0.08}',
    b'{"type":"region","id":"building","polygon":[[0,0],[50,0],[50,50],[0,50]],"z_min":6.0,'
    b'"z_max":9.5,"inside":true,"applies_to":["n1","n2"]}',
    b'{"type":"candidate","a":"n1","b":"n2","range_est":10.0,"los":true,"angle_ok":false}',
    b'{"type":"measure","a":"n1","b":"n2","reason":"spanning tree"}',
    b'{"type":"truth","t":1.7,"id":"n1","xyz":[1.0,1.0,7.6],"yaw":0.3,"group":"hop1-static"}',
    b'{"type":"estimate","t":1.8,"id":"n1","xyz":[1.0,1.1,7.6],'
    b'"cov":[[1,0,0],[0,1,0],[0,0,1]],"vel":[0.1,0.0,0.0]}',
)


# ---------------------------------------------------------------------------------------------
# checking and the run


@dataclass
class Problem:
    """One way a reader failed one input: an untyped exception or a broken invariant."""

    target: str
    mode: str  # "lenient" or "strict"
    kind: str  # "untyped exception" or "invariant"
    detail: str  # the traceback, or what did not add up
    data: bytes = b""
    mutation: str = ""

    def describe(self) -> str:
        head = f"{self.target} ({self.mode}, {self.mutation}): {self.kind}"
        return f"{head}\n  input: {self.data[:300]!r}\n  " + self.detail.strip().replace(
            "\n", "\n  "
        )


def check_input(name: str, target: Target, data: bytes) -> tuple[ReadReport | None, list[Problem]]:
    """Read `data` with `target` lenient and strict; the lenient report and what went wrong."""
    problems: list[Problem] = []
    try:
        report: ReadReport | None = target.parse(data, False)
    except Exception:
        problems.append(Problem(name, "lenient", "untyped exception", traceback.format_exc()))
        report = None
    if report is not None:
        problems += _invariants(name, target, data, report)
    try:
        strict = target.parse(data, True)
    except target.strict_error:
        if report is not None and report.bad == 0:
            problems.append(Problem(name, "strict", "invariant", "raised on a clean input"))
    except Exception:
        problems.append(Problem(name, "strict", "untyped exception", traceback.format_exc()))
    else:
        if report is not None and (report.bad or strict.records != report.records):
            detail = f"did not raise ({report.bad} bad lines when lenient)"
            problems.append(Problem(name, "strict", "invariant", detail))
    return report, problems


def _invariants(name: str, target: Target, data: bytes, report: ReadReport) -> list[Problem]:
    seen = report.records + report.bad + report.blank
    wrong = []
    if seen != report.lines:
        wrong.append(f"records + bad + blank = {seen}, but {report.lines} lines were read")
    if target.count_lines is not None:
        expected = target.count_lines(data)
        if report.records + report.bad != expected:
            wrong.append(f"records + bad = {report.records + report.bad}, not {expected}")
    return [Problem(name, "lenient", "invariant", text) for text in wrong]


@dataclass
class FuzzReport:
    """What a fuzz run fed the readers and what came back."""

    seed: int
    inputs: int = 0  # mutated windows, one mutated line each
    runs: int = 0  # reader calls: inputs x targets x (lenient, strict)
    lines: int = 0
    records: int = 0
    bad: int = 0
    untyped: int = 0
    invariant: int = 0
    seconds: float = 0.0
    by_mutation: Counter[str] = field(default_factory=Counter)
    failures: list[Problem] = field(default_factory=list)

    @property
    def inputs_per_s(self) -> float:
        return self.inputs / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        """A few lines for a person: the totals, the speed, and the first failures in full."""
        rows = [
            f"fuzz (seed {self.seed}): {self.inputs} mutated inputs, {self.runs} reader runs, "
            f"{self.lines} lines -> {self.records} records, {self.bad} bad lines",
            f"  untyped exceptions: {self.untyped}, broken invariants: {self.invariant}",
            f"  {self.seconds:.1f} s, {self.inputs_per_s:.0f} inputs/s",
        ]
        rows += [p.describe() for p in self.failures]
        return "\n".join(rows)

    def add(self, report: ReadReport | None, problems: list[Problem]) -> None:
        self.runs += 2
        if report is not None:
            self.lines += report.lines
            self.records += report.records
            self.bad += report.bad
        for problem in problems:
            if problem.kind == "untyped exception":
                self.untyped += 1
            else:
                self.invariant += 1
            if len(self.failures) < KEEP_FAILURES:
                self.failures.append(problem)


def fuzz_readers(
    targets: dict[str, Target], n_inputs: int, seed: int, corpus: Sequence[bytes] | None = None
) -> FuzzReport:
    """Feed `n_inputs` mutated inputs to every target (the same input to all that share the
    default corpus: `corpus`, else the fgloc log's); deterministic for a seed."""
    rng, out = random.Random(seed), FuzzReport(seed)
    started = time.perf_counter()
    default = corpus or log_corpus()
    for _ in range(n_inputs):
        out.inputs += 1
        shared = mutate(rng, default)
        out.by_mutation[shared[0]] += 1
        for name, target in targets.items():
            mutation, plain = mutate(rng, target.corpus()) if target.corpus else shared
            data = target.wrap(rng, plain)
            report, problems = check_input(name, target, data)
            for problem in problems:
                problem.data, problem.mutation = data, mutation
            out.add(report, problems)
    out.seconds = time.perf_counter() - started
    return out


def fuzz_log_reader(n_inputs: int = 10_000, seed: int = 0) -> FuzzReport:
    """Fuzz every reader of the fgloc log format (`TARGETS`) with `n_inputs` mutated inputs
    each; `FuzzReport.summary()` is the text to print, `untyped` the count that must be 0."""
    log_corpus()  # built once, outside the timing
    return fuzz_readers(TARGETS, n_inputs, seed)
