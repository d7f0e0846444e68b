"""Fuzz harness of the log readers: real log lines, mutated, through every registered reader in
lenient and strict mode, checking that the readers are total.

A reader passes an input when, lenient, it raises nothing at all and accounts for every line
(`records + bad + blank == lines`, and for plain line-based input `records + bad` equals the
non-blank lines counted here independently); and, strict, it raises nothing but its typed error,
exactly when the lenient run found a bad line. Anything else is an untyped exception or a broken
invariant, and the first few are kept with the input and the traceback.

Each input is a window of 1 to 8 consecutive real lines with exactly one line mutated (byte
flips, deletions, insertions, truncation, random bytes, non-UTF-8, type swaps, duplicated,
dropped, renamed or swapped fields, huge, NaN, infinite and negative numbers, huge integers,
deep nesting, time jumps, overlong lines), sometimes reshuffled as a window (swapped,
duplicated, joined or split lines) or cut as a whole; a reader's `wrap` can then encode it (the
gzip reader compresses it and corrupts the stream). A new reader (a dataset converter, a device
protocol) is one `TARGETS` line, with its own corpus where its format differs.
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

from fgloc.core.errors import LogFormatError
from fgloc.io.logformat import ReadReport, iter_records, read_log, record_to_json
from fgloc.io.sources import MAX_LINE_BYTES, iter_stream_lines

SAMPLE_LOG = Path(__file__).resolve().parents[1] / "datasets" / "trackio-sim" / "log.jsonl.gz"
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
# mutations of one line: (rng, line) -> line

_PLACEHOLDER = '"\\u0000fuzz\\u0000"'
_INVALID_UTF8 = (b"\xff", b"\xc0\xaf", b"\xed\xa0\x80", b"\x80", b"\xe2\x82", b"\xf8\x88\x80\x80")
_CONTROL = (b"\x00", b"\r", b"\x0b", b"\x1c", b"\xef\xbb\xbf", b"\t", b"\xc2\x85")
_VALUES = (
    "0", "-1", "1.5", '""', '"x"', '"1.0"', "[]", "[1,2,3]", '["a","b","c"]', "null", "true",
    "false", "{}", '{"a":1}', "[[1,2,3],[4,5,6],[7,8,9]]", "[1,2]", "[1,2,3,4]", "[null,1,2]",
)  # fmt: skip
_NUMBERS = (
    "1e308", "-1e308", "1e400", "-1e400", "NaN", "Infinity", "-Infinity", "-0.0", "0", "-1",
    "1e-320", "9" * 400, "-" + "9" * 400, "9" * 5000, "1" + "0" * 20, "1.7e9", "1e12",
    "1.0000001e12", "-1e13", "123456789012345678901234567890.5", "0x10", "01", "1_000", "+1",
    ".5", "1.", "1e", "--1",
)  # fmt: skip
_STRINGS = (
    '""', '"\\ud800"', '"\\udfff\\ud800"', '"\\u0000"', '"\\u00fc"', '"a\\nb"', '"n1"',
    '"uav"', '"' + "a" * 100_000 + '"', '"\\"', "'n1'",
)  # fmt: skip


def _flip_bytes(rng: random.Random, line: bytes) -> bytes:
    out = bytearray(line or b" ")
    for _ in range(rng.randint(1, 4)):
        out[rng.randrange(len(out))] ^= rng.randrange(1, 256)
    return bytes(out)


def _delete_bytes(rng: random.Random, line: bytes) -> bytes:
    at = rng.randrange(len(line) + 1)
    return line[:at] + line[at + rng.randint(1, 10) :]


def _insert_bytes(rng: random.Random, line: bytes) -> bytes:
    return _insert(rng, line, rng.randbytes(rng.randint(1, 10)))


def _insert(rng: random.Random, line: bytes, piece: bytes) -> bytes:
    at = rng.randrange(len(line) + 1)
    return line[:at] + piece + line[at:]


def _truncate(rng: random.Random, line: bytes) -> bytes:
    return line[: rng.randrange(len(line) + 1)]


def _random_bytes(rng: random.Random, line: bytes) -> bytes:
    return rng.randbytes(rng.randrange(200))


def _not_utf8(rng: random.Random, line: bytes) -> bytes:
    return _insert(rng, line, rng.choice(_INVALID_UTF8))


def _control_chars(rng: random.Random, line: bytes) -> bytes:
    return _insert(rng, line, rng.choice(_CONTROL))


def _overlong(rng: random.Random, line: bytes) -> bytes:
    pad = b"x" * (MAX_LINE_BYTES + rng.randint(-2, 1000) - len(line))
    return line[:-1] + b',"pad":"' + pad + b'"}'


def _json_object(line: bytes) -> dict[str, object] | None:
    try:
        obj = json.loads(line)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) and obj else None


def _with_raw(rng: random.Random, line: bytes, raw: str, key: str | None = None) -> bytes:
    """The line with the raw JSON text `raw` at a random key (or `key`), or inside a list."""
    obj = _json_object(line)
    if obj is None:
        return _insert(rng, line, raw.encode())
    key = key if key in obj else rng.choice(list(obj))
    value = obj[key]
    if isinstance(value, list) and value and rng.random() < 0.5:
        value = list(value)
        value[rng.randrange(len(value))] = "\0fuzz\0"
        obj[key] = value
    else:
        obj[key] = "\0fuzz\0"
    return json.dumps(obj).replace(_PLACEHOLDER, raw).encode()


def _type_swap(rng: random.Random, line: bytes) -> bytes:
    return _with_raw(rng, line, rng.choice(_VALUES))


def _weird_number(rng: random.Random, line: bytes) -> bytes:
    return _with_raw(rng, line, rng.choice(_NUMBERS))


def _odd_string(rng: random.Random, line: bytes) -> bytes:
    return _with_raw(rng, line, rng.choice(_STRINGS))


def _deep_nesting(rng: random.Random, line: bytes) -> bytes:
    depth = rng.choice((10, 500, 990, 1001, 5000, 100_000))
    raw = rng.choice(("[" * depth + "]" * depth, '{"a":' * depth + "1" + "}" * depth, "[" * depth))
    return _with_raw(rng, line, raw)


def _time_jump(rng: random.Random, line: bytes) -> bytes:
    obj = _json_object(line)
    key = rng.choice(("t", "t0"))
    if obj is None or not isinstance(obj.get(key), int | float):
        return _with_raw(rng, line, rng.choice(("0", "-1", "1e12", "1e12", "1.7e9")), key)
    jump = rng.choice((7200, -7200, 1e9, -1e9, 1.5, -1.5, 0.999, -0.999, 1e12, -2e12))
    obj[key] = obj[key] + jump  # type: ignore[operator]
    return json.dumps(obj).encode()


def _drop_field(rng: random.Random, line: bytes) -> bytes:
    obj = _json_object(line)
    if obj is None:
        return _truncate(rng, line)
    del obj[rng.choice(list(obj))]
    return json.dumps(obj).encode()


def _duplicate_field(rng: random.Random, line: bytes) -> bytes:
    obj = _json_object(line)
    if obj is None:
        return line + line
    key = json.dumps(rng.choice(list(obj)))
    raw = f"{key}:{rng.choice(_VALUES + _NUMBERS[:12])}"
    body = json.dumps(obj)[1:-1]
    return ("{" + (f"{raw},{body}" if rng.random() < 0.5 else f"{body},{raw}") + "}").encode()


def _swap_fields(rng: random.Random, line: bytes) -> bytes:
    obj = _json_object(line)
    if obj is None or len(obj) < 2:
        return _flip_bytes(rng, line)
    a, b = rng.sample(list(obj), 2)
    obj[a], obj[b] = obj[b], obj[a]
    return json.dumps(obj).encode()


def _rename_field(rng: random.Random, line: bytes) -> bytes:
    obj = _json_object(line)
    if obj is None:
        return _flip_bytes(rng, line)
    old = rng.choice(list(obj))
    new = rng.choice(("t", "t0", "id", "a", "b", "xyz", "sigma", "type", old.upper(), old[:-1]))
    obj = {new if k == old else k: v for k, v in obj.items()}
    return json.dumps(obj).encode()


def _retype(rng: random.Random, line: bytes) -> bytes:
    kinds = ("anchor", "fix", "range", "peer", "odometry", "estimate", "truth", "imu", "", "RANGE")
    raw = json.dumps(rng.choice(kinds)) if rng.random() < 0.8 else rng.choice(_VALUES)
    return _with_raw(rng, line, raw, key="type")


LineMutation = Callable[[random.Random, bytes], bytes]
# name -> (mutation, weight)
LINE_MUTATIONS: dict[str, tuple[LineMutation, float]] = {
    "bit flip": (_flip_bytes, 2.0),
    "delete bytes": (_delete_bytes, 1.0),
    "insert bytes": (_insert_bytes, 1.0),
    "truncate": (_truncate, 1.0),
    "random bytes": (_random_bytes, 1.0),
    "not UTF-8": (_not_utf8, 1.0),
    "control chars": (_control_chars, 0.5),
    "type swap": (_type_swap, 2.0),
    "weird number": (_weird_number, 2.0),
    "odd string": (_odd_string, 1.0),
    "deep nesting": (_deep_nesting, 0.5),
    "time jump": (_time_jump, 2.0),
    "drop field": (_drop_field, 1.0),
    "duplicate field": (_duplicate_field, 1.0),
    "swap fields": (_swap_fields, 1.0),
    "rename field": (_rename_field, 1.0),
    "retype": (_retype, 1.0),
    "overlong line": (_overlong, 0.02),
}


# ---------------------------------------------------------------------------------------------
# mutations of a window of lines, and of the whole input


def _reshuffle(rng: random.Random, lines: list[bytes]) -> list[bytes]:
    """Swap, duplicate, delete, join or split lines, or add blank ones."""
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    kind = rng.randrange(6)
    if kind == 0:
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == 1:
        lines.insert(j, lines[i])
    elif kind == 2 and len(lines) > 1:
        del lines[i]
    elif kind == 3 and i + 1 < len(lines):
        lines[i : i + 2] = [lines[i] + lines[i + 1]]
    elif kind == 4:
        at = rng.randrange(len(lines[i]) + 1)
        lines[i : i + 1] = [lines[i][:at], lines[i][at:]]
    else:
        lines.insert(j, rng.choice((b"", b"   ", b"\r", b"\t \t", b"\x0c")))
    return lines


def mutate(rng: random.Random, corpus: Sequence[bytes]) -> tuple[str, bytes]:
    """One fuzz input: the name of its line mutation and the bytes of a mutated window."""
    start = rng.randrange(len(corpus))
    lines = list(corpus[start : start + rng.randint(1, 8)])
    names = list(LINE_MUTATIONS)
    name = rng.choices(names, weights=[w for _, w in LINE_MUTATIONS.values()])[0]
    at = rng.randrange(len(lines))
    lines[at] = LINE_MUTATIONS[name][0](rng, lines[at])
    if rng.random() < 0.3:
        lines = _reshuffle(rng, lines)
    ending = b"\r\n" if rng.random() < 0.2 else b"\n"
    data = ending.join(lines) + (ending if rng.random() < 0.8 else b"")
    if rng.random() < 0.05:
        data = data[: rng.randrange(len(data) + 1)]
    return name, data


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
