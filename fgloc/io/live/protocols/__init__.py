"""Device protocols: bytes from a link become log-format records.

Each protocol is a `Decoder`: `feed(data, t)` takes the bytes of one read (arrived at host
time `t`) and returns the records completed by them; it never raises on what the bytes hold.
A frame that cannot be parsed raises `FrameError` inside the protocol's frame parser (the one
error its fuzzing may see) and is counted here. `reset()` is called when the link comes back:
a half-received frame is dropped (counted `partial`) and parsing resynchronizes.

A decoder that sees bytes it cannot explain (at least 32, neither frames nor the device's
other output such as a shell prompt) and no valid frame for `DETECT_S` (1 s, by arrival
time since the first byte of the connection) asks the
other protocols whether they recognize the bytes, and reports the source as `wrong protocol`
(or `no valid frame: wrong baud rate or protocol`); a recognized other protocol is not parsed
as garbage forever: its bytes are captured and counted, and parsing stops until the link is
reconnected.

A record a decoder builds (`records_of`, `jsonl`) is checked against the plausibility bands
(`fgloc.io.logformat.check_limits`, the context's `limits`) as the log reader checks a line: one
outside them is skipped and counted as a bad frame, by reason (`bad: implausible range: ...`).
"""

from __future__ import annotations

from collections.abc import Callable

from fgloc.io.live.protocols.base import (
    DETECT_S,
    MAX_COORD_M,
    MAX_DISTANCE_M,
    MIN_UNEXPLAINED,
    PROTOCOLS,
    SNIFF_BYTES,
    Decoder,
    DeviceReport,
    FrameError,
    Ranged,
    SourceContext,
    finite,
    register,
)

__all__ = [
    "DETECT_S",
    "MAX_COORD_M",
    "MAX_DISTANCE_M",
    "MIN_UNEXPLAINED",
    "PROTOCOLS",
    "SNIFF_BYTES",
    "Decoder",
    "DeviceReport",
    "FrameError",
    "Ranged",
    "SourceContext",
    "finite",
    "register",
]


def protocol_names() -> list[str]:
    _load()
    return sorted(PROTOCOLS)


def decoder_for(name: str, ctx: SourceContext) -> Decoder:
    """A decoder of protocol `name`; an unknown name is a ConfigError."""
    from fgloc.core.errors import ConfigError

    _load()
    if name not in PROTOCOLS:
        raise ConfigError(f"unknown protocol '{name}': use one of {', '.join(sorted(PROTOCOLS))}")
    return PROTOCOLS[name](ctx)


def frame_parser(name: str) -> Callable[[bytes], object]:
    """The protocol's frame parser alone (what the fuzz benchmark hammers)."""
    _load()
    parse: Callable[[bytes], object] = getattr(PROTOCOLS[name], "parse_frame")  # noqa: B009
    return parse


def _load() -> None:
    from fgloc.io.live.protocols import dwm_shell, dwm_tlv, jsonl  # noqa: F401 (they register)
