"""Raw capture files: every byte a source received, with its arrival time, before parsing.

A capture (`DIR/capture.<n>.fgcap`, one per source) is a header line and then frames:

    b"FGCAP1 " + JSON header + b"\n"
    frame: struct "<QdBI" (seq, t, kind, length) + length bytes

`seq` orders the events of all the sources of a run (one counter, taken under one lock with
`t`, so seq order is arrival order); `t` is the host's arrival time (Unix s); `kind` is RX
(bytes received), TX (bytes fgloc sent, e.g. the command that starts a stream) or EVENT (a
JSON note: the link went down or came back). Each frame is written with one `os.write`, so
the kernel holds it the moment it is written: a SIGKILL loses nothing received, and a reader
stops cleanly at the last complete frame.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgloc.core.errors import FglocError
from fgloc.io.outputs import AppendFile

MAGIC = b"FGCAP1 "
FRAME = struct.Struct("<QdBI")
RX, TX, EVENT = 0, 1, 2
KIND_NAMES = {RX: "rx", TX: "tx", EVENT: "event"}
MAX_FRAME_BYTES = 1 << 24


class CaptureError(FglocError):
    """A file is not a capture, or its header cannot be read."""

    exit_code = 2


@dataclass(frozen=True, slots=True)
class Frame:
    """One event of a source: `data` arrived (or was sent, or happened) at host time `t`."""

    seq: int
    t: float
    kind: int
    data: bytes
    source: int = 0


def capture_name(index: int) -> str:
    return f"capture.{index}.fgcap"


class CaptureWriter:
    """Appends frames to one capture file, each in one `os.write` call."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self.file = AppendFile(path, truncate=True)
        self.file.write(MAGIC + json.dumps(header, separators=(",", ":")).encode() + b"\n")
        self.bytes_rx = 0

    def append(self, frame: Frame) -> None:
        self.file.write(FRAME.pack(frame.seq, frame.t, frame.kind, len(frame.data)) + frame.data)
        if frame.kind == RX:
            self.bytes_rx += len(frame.data)

    def close(self) -> None:
        self.file.close()


@dataclass
class Capture:
    """A capture read back: its header, its complete frames, and whether it ended mid-frame."""

    path: Path
    header: dict[str, Any]
    frames: list[Frame]
    truncated: bool = False


def read_capture(path: Path, source: int | None = None) -> Capture:
    """A capture file up to its last complete frame (a run killed mid-write ends there)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise CaptureError(f"{path}: cannot read ({err.strerror or err})") from err
    if not data.startswith(MAGIC) or b"\n" not in data:
        raise CaptureError(f"{path}: not an fgloc capture (no FGCAP1 header)")
    end = data.index(b"\n")
    try:
        header = json.loads(data[len(MAGIC) : end])
    except ValueError as err:
        raise CaptureError(f"{path}: the capture header is not JSON ({err})") from err
    if not isinstance(header, dict):
        raise CaptureError(f"{path}: the capture header is not a JSON object")
    index = int(header.get("index", 0)) if source is None else source
    frames, pos, truncated = [], end + 1, False
    while pos < len(data):
        if pos + FRAME.size > len(data):
            truncated = True
            break
        seq, t, kind, length = FRAME.unpack_from(data, pos)
        body = data[pos + FRAME.size : pos + FRAME.size + length]
        if len(body) < length or length > MAX_FRAME_BYTES:
            truncated = True
            break
        frames.append(Frame(seq, t, kind, body, index))
        pos += FRAME.size + length
    return Capture(path, header, frames, truncated)


def merged_frames(captures: list[Capture]) -> Iterator[Frame]:
    """The frames of several captures of one run in the order they happened (by seq)."""
    return iter(sorted((f for c in captures for f in c.frames), key=lambda f: f.seq))
