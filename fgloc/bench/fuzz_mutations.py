"""Mutations of real log lines for the reader fuzz (`fgloc.bench.fuzz`): of one line (byte
flips, deletions, insertions, truncation, random bytes, non-UTF-8, control characters, type
swaps, weird numbers, odd strings, deep nesting, time jumps, dropped, duplicated, swapped or
renamed fields, a new type, overlong lines), then of the window of lines it sits in
(reshuffled, cut). `mutate` makes one fuzz input from a corpus; deterministic for an rng."""

from __future__ import annotations

import json
import random
from collections.abc import Callable, Sequence

from fgloc.io.sources import MAX_LINE_BYTES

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
