"""Cutting a byte stream into lines, for the text protocols: bounded, resynchronizing."""

from __future__ import annotations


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
