"""Cutting a byte stream into lines, for the text protocols: bounded, resynchronizing;
and the decoder of a line protocol, which parses each whole line."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from fgloc.io.live.protocols.base import Decoder, FrameError, SourceContext


class Lines:
    """Whole lines out of chunks; a line longer than `max_bytes` is dropped up to its newline
    (counted by the caller through `overlong`)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.buf = bytearray()
        self.skipping = False
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        out: list[bytes] = []
        pieces = data.split(b"\n")
        for piece in pieces[:-1]:
            if self.skipping:
                self.skipping = False
            elif len(self.buf) + len(piece) > self.max_bytes:
                self.overlong += 1
            else:
                out.append(bytes(self.buf + piece).rstrip(b"\r"))
            self.buf = bytearray()
        if not self.skipping:
            self.buf += pieces[-1]
            if len(self.buf) > self.max_bytes:
                self.overlong += 1
                self.buf, self.skipping = bytearray(), True
        return out

    def drop(self) -> bool:
        """Forget a half line; True if there was one."""
        had = bool(self.buf) or self.skipping
        self.buf, self.skipping = bytearray(), False
        return had


class LineDecoder(Decoder):
    """A protocol of text lines: each whole line (at most `max_line` bytes) goes through the
    subclass's `parse_frame`; a line it refuses is a bad frame, counted with its bytes."""

    max_line = 2048

    def __init__(self, ctx: SourceContext) -> None:
        super().__init__(ctx)
        self.lines = Lines(self.max_line)

    @staticmethod
    def parse_frame(line: bytes) -> Any:
        raise NotImplementedError

    def _parsed(self, data: bytes) -> Iterator[tuple[bytes, Any]]:
        """Each line `data` completes with what `parse_frame` made of it (None: not data);
        the refused ones counted as bad frames, the overlong ones as `overlong_lines`."""
        for line in self.lines.feed(data):
            try:
                frame = self.parse_frame(line)
            except FrameError as err:
                self.frame_bad(err, len(line) + 1)
                continue
            yield line, frame
        self.counts["overlong_lines"] = self.lines.overlong

    def _drop_partial(self) -> bool:
        return self.lines.drop()

    def _pending_bytes(self) -> int:
        return len(self.lines.buf)
