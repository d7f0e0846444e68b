"""Fuzzing the device protocols: real frames of each protocol, mutated, through its frame
parser (which may raise only its typed `FrameError`) and through its stream decoder (which
may raise nothing at all, fed the bytes in random chunks with random resets).

The seeds are frames the emulator writes for a short TrackIO scenario (as the DWM1001's
published formats lay them out). Mutations: byte flips, deletions, insertions, truncation,
duplication, random bytes, splices of two frames, numbers swapped for huge, negative, NaN or
non-numeric text (shell), and counts and lengths set wrong (TLV).
"""

from __future__ import annotations

import random
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from fgloc.bench.harness import Col, table
from fgloc.io.live.protocols import FrameError, SourceContext, decoder_for, frame_parser
from fgloc.io.live.protocols.dwm_tlv import encode_response

PROTOCOLS = ("jsonl", "dwm1001-shell", "dwm1001-tlv")
KEEP = 5


def corpus(protocol: str) -> list[bytes]:
    """Real frames of the protocol (without the line ending for the text protocols)."""
    from fgloc.sim.emulator import dwm_reports, jsonl_script, lec_line
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio

    records = list(simulate_trackio(TrackioScenario(seed=3, duration_s=4.0)).records)
    if protocol == "jsonl":
        return [f.rstrip(b"\n") for _, f in jsonl_script(records)[0].frames]
    reports = [r for s in dwm_reports(records) for _, r in s.reports]
    if protocol == "dwm1001-shell":
        return [lec_line(r).rstrip(b"\r\n") for r in reports] + [
            b"POS,1.00,2.00,0.50,77",
            b"1151[5.00,8.00,2.25]=6.48 0CA8[0.00,8.00,2.25]=6.51 le_us=2576 "
            b"est[6.24,1.37,1.17,100]",
            b"dwm> ",
        ]
    return [encode_response(r) for r in reports] + [b"\x40\x01\x02"]


def _mutate(rng: random.Random, frame: bytes, other: bytes, protocol: str) -> tuple[str, bytes]:
    b = bytearray(frame)
    kind = rng.choice(
        ["flip", "delete", "insert", "truncate", "duplicate", "random", "splice", "field", "length"]
    )
    if kind == "flip" and b:
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == "delete" and b:
        i = rng.randrange(len(b))
        del b[i : i + rng.randint(1, 8)]
    elif kind == "insert":
        i = rng.randint(0, len(b))
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    elif kind == "truncate":
        b = b[: rng.randint(0, len(b))]
    elif kind == "duplicate" and b:
        i = rng.randrange(len(b))
        b[i:i] = b[i : i + rng.randint(1, 20)]
    elif kind == "random":
        b = bytearray(rng.randbytes(rng.randint(0, 300)))
    elif kind == "splice":
        b = b[: rng.randint(0, len(b))] + other[rng.randint(0, len(other)) :]
    elif kind == "field" and protocol != "dwm1001-tlv":
        parts = bytes(b).split(b",")
        weird = [b"", b"-1", b"nan", b"inf", b"1e400", b"9" * 30, b"0x1F", b"AN", b"\xff", b"-0"]
        parts[rng.randrange(len(parts))] = rng.choice(weird)
        b = bytearray(b",".join(parts))
    elif kind == "length" and protocol == "dwm1001-tlv" and len(b) > 20:
        b[rng.choice([1, 4, 19, 20])] = rng.randrange(256)
    return kind, bytes(b)


@dataclass
class ProtocolFuzz:
    protocol: str
    inputs: int = 0
    typed: int = 0
    parsed: int = 0
    stream_inputs: int = 0
    untyped: list[str] = field(default_factory=list)
    by_mutation: Counter[str] = field(default_factory=Counter)
    seconds: float = 0.0


@dataclass
class ProtocolFuzzReport:
    rows: list[ProtocolFuzz]

    @property
    def untyped(self) -> int:
        return sum(len(r.untyped) for r in self.rows)

    def table(self) -> str:
        columns = [
            Col("protocol", 15, align="<"),
            Col("inputs", 9),
            Col("parsed", 9),
            Col("FrameError", 12),
            Col("streamed", 10),
            Col("untyped", 9),
            Col("s", 7, ".1f"),
        ]
        lines = [
            [r.protocol, r.inputs, r.parsed, r.typed, r.stream_inputs, len(r.untyped), r.seconds]
            for r in self.rows
        ]
        failures = [f"{r.protocol}: {u}" for r in self.rows for u in r.untyped[:KEEP]]
        return table(columns, lines, notes=failures, rule=False)


def _stream_once(protocol: str, data: bytes, rng: random.Random) -> None:
    from fgloc.io.live.mapping import mapping_from_json

    mapping = mapping_from_json({"devices": {"1000": "a", "1001": {"node": "b", "anchor": True}}})
    ctx = SourceContext("fuzz", mapping, mapping.device("1000"))
    dec = decoder_for(protocol, ctx)
    t, pos = 0.0, 0
    while pos < len(data):
        n = rng.randint(1, 64)
        dec.feed(data[pos : pos + n], t)
        pos, t = pos + n, t + rng.random() * 0.3
        if rng.random() < 0.05:
            dec.reset()


def fuzz_protocol(protocol: str, n_inputs: int, seed: int = 0) -> ProtocolFuzz:
    """`n_inputs` mutated frames through the parser, and every 10th window (with neighbours)
    through the stream decoder."""
    rng = random.Random(seed)
    seeds = corpus(protocol)
    parse: Callable[[bytes], object] = frame_parser(protocol)
    sep = b"\n" if protocol == "jsonl" else b"\r\n" if protocol == "dwm1001-shell" else b""
    row = ProtocolFuzz(protocol)
    start = time.perf_counter()
    for _ in range(n_inputs):
        kind, data = _mutate(rng, rng.choice(seeds), rng.choice(seeds), protocol)
        row.inputs += 1
        row.by_mutation[kind] += 1
        try:
            parse(data)
            row.parsed += 1
        except FrameError:
            row.typed += 1
        except Exception as err:
            row.untyped.append(f"parse {kind} {data[:80]!r}: {type(err).__name__}: {err}")
        if row.inputs % 10 == 0:
            window = sep.join([rng.choice(seeds), data, rng.choice(seeds)]) + sep
            row.stream_inputs += 1
            try:
                _stream_once(protocol, window, rng)
            except Exception:
                row.untyped.append(f"stream {kind} {window[:80]!r}: {traceback.format_exc(-1)}")
    row.seconds = time.perf_counter() - start
    return row


def fuzz_protocols(n_inputs: int, seed: int = 0) -> ProtocolFuzzReport:
    return ProtocolFuzzReport([fuzz_protocol(p, n_inputs, seed) for p in PROTOCOLS])
