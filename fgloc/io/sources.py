"""Where measurement lines come from: a log file (`.jsonl`, `.jsonl.gz`) or a serial port
(`serial:///dev/ttyUSB0?baud=115200`, one JSON record per line from a device or gateway).
One small protocol and a factory, so a new source is one new class.

Sources deliver raw `bytes` lines (without their newline) and leave decoding to the reader, so
one bad byte costs one line. A line a source cannot deliver whole comes as a `LineFault`
instead, in its place: a line longer than `MAX_LINE_BYTES` (consumed to its newline without
being held in memory), or the point where a gzip stream turned out corrupt or truncated (the
source ends there; every line before it has been delivered).
"""

from __future__ import annotations

import sys
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import IO, Any, Protocol
from urllib.parse import parse_qs, urlparse

from fgloc.core.errors import LogFormatError, SourceError

MAX_LINE_BYTES = 1 << 20  # 1 MiB, not counting the newline
KEEP_HEAD_BYTES = 120  # how much of a faulty line is kept to show
GZIP_MAGIC = b"\x1f\x8b"
_GZIP_WBITS = 16 + zlib.MAX_WBITS  # zlib reads the gzip header and checks the CRC and length
_CHUNK = 1 << 16
_GZIP_FAULT = "gzip stream corrupt: "
_NOT_GZIP = {"incorrect header check", "unknown compression method", "unknown header flags set"}


@dataclass(frozen=True)
class LineFault:
    """A line that could not be read as a line: why, and the first bytes of it if any."""

    reason: str
    head: bytes = b""


class LineSource(Protocol):
    name: str

    def lines(self) -> Iterator[bytes | LineFault]:
        """Raw lines without their newline, one record each, as they arrive."""
        ...


class _LineSplitter:
    """Cuts byte chunks into lines of at most `MAX_LINE_BYTES`; a longer one becomes a fault."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._head: bytes | None = None  # set while inside an overlong line

    def feed(self, chunk: bytes) -> list[bytes | LineFault]:
        pieces = chunk.split(b"\n")
        out: list[bytes | LineFault] = []
        for piece in pieces[:-1]:
            if not self._buf and self._head is None and len(piece) <= MAX_LINE_BYTES:
                out.append(piece)  # the common case: a whole line inside one chunk
            else:
                self._add(piece)
                out.append(self._take())
        self._add(pieces[-1])
        return out

    def end(self) -> list[bytes | LineFault]:
        """The last line, if the stream did not end with a newline."""
        return [self._take()] if self._buf or self._head is not None else []

    def fault(self, reason: str) -> LineFault:
        """The line being read, given up for `reason`."""
        head = self._head if self._head is not None else bytes(self._buf[:KEEP_HEAD_BYTES])
        self._buf, self._head = bytearray(), None
        return LineFault(reason, head)

    def _add(self, piece: bytes) -> None:
        if self._head is not None:
            return
        self._buf += piece
        if len(self._buf) > MAX_LINE_BYTES:
            self._head, self._buf = bytes(self._buf[:KEEP_HEAD_BYTES]), bytearray()

    def _take(self) -> bytes | LineFault:
        if self._head is not None:
            return self.fault(f"line longer than {MAX_LINE_BYTES} bytes")
        line, self._buf = bytes(self._buf), bytearray()
        return line


def _read_chunks(stream: IO[bytes]) -> Iterator[bytes]:
    while chunk := stream.read(_CHUNK):
        yield chunk


def _gunzip(chunks: Iterable[bytes]) -> Iterator[bytes]:
    """The decompressed bytes of gzip members in a row (zero padding after them is ignored).

    On corrupt data everything up to the bad byte comes out first, then `zlib.error`; data that
    stops before the end of a member raises EOFError.
    """
    inflater, started = zlib.decompressobj(_GZIP_WBITS), False
    for chunk in chunks:
        data, started = chunk, True
        while data:
            if inflater.eof:
                if not data.strip(b"\0"):
                    break
                inflater = zlib.decompressobj(_GZIP_WBITS)
            yield from _inflate(inflater, data)
            data = inflater.unused_data if inflater.eof else inflater.unconsumed_tail
    if started and not inflater.eof:
        raise EOFError("truncated: the data ends before the end of the compressed stream")


def _inflate(inflater: Any, data: bytes) -> Iterator[bytes]:
    """Decompress `data` (at most one chunk of output); on an error, replay it byte by byte
    from a copy so that the output up to the bad byte is not lost with it."""
    before = inflater.copy()
    try:
        out = inflater.decompress(data, _CHUNK)
    except zlib.error:
        for i in range(len(data)):
            yield before.decompress(data[i : i + 1])  # raises at the bad byte
        raise
    yield out


def iter_stream_lines(stream: IO[bytes], gzipped: bool = False) -> Iterator[bytes | LineFault]:
    """The lines of a binary log stream, gunzipped if `gzipped` or if it starts like gzip.

    Never raises on what the stream holds: a stream that breaks (corrupt gzip, a read error)
    ends with one LineFault saying why, in place of the line it broke in.
    """
    splitter, gunzip = _LineSplitter(), gzipped
    try:
        chunks = _read_chunks(stream)
        head = next(chunks, b"")
        chunks = chain([head], chunks)
        gunzip = gzipped or head.startswith(GZIP_MAGIC)
        if gunzip:
            chunks = _gunzip(chunks)
        for chunk in chunks:
            yield from splitter.feed(chunk)
    except (OSError, EOFError, zlib.error) as err:
        yield splitter.fault(f"{_GZIP_FAULT}{err}" if gunzip else f"read failed: {err}")
        return
    yield from splitter.end()


def _first_line_readable(
    lines: Iterator[bytes | LineFault], name: str, named_gz: bool
) -> Iterator[bytes | LineFault]:
    """`lines`, unless the stream is not gzip at all (random bytes, plain text named `.gz`):
    that is a LogFormatError saying so, not a log that seems to hold no records. A gzip
    stream corrupt or cut later (even within its first line) is read up to the break."""
    first = next(lines, None)
    if isinstance(first, LineFault) and first.reason.startswith(_GZIP_FAULT):
        cause = first.reason.removeprefix(_GZIP_FAULT).rpartition(": ")[2]
        if cause in _NOT_GZIP:
            hint = "; a plain JSON Lines log is named .jsonl" if named_gz else ""
            raise LogFormatError(name, 0, f"not a gzip file ({cause}){hint}")
    if first is not None:
        yield first
        yield from lines


class FileSource:
    """The lines of a log file, a named pipe, or (path `-`) standard input: gzip if its name
    ends in `.gz` or its first bytes say so."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.name = "stdin" if str(path) == "-" else str(path)

    def lines(self) -> Iterator[bytes | LineFault]:
        named_gz = self.path.suffix == ".gz"
        if str(self.path) == "-":
            lines = iter_stream_lines(sys.stdin.buffer)
            yield from _first_line_readable(lines, self.name, named_gz=False)
            return
        with self._open() as stream:
            lines = iter_stream_lines(stream, gzipped=named_gz)
            yield from _first_line_readable(lines, self.name, named_gz)

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")  # the caller closes it
        except FileNotFoundError as err:
            raise LogFormatError(self.name, 0, "no such file") from err
        except IsADirectoryError as err:
            raise LogFormatError(
                self.name, 0, "is a directory, not a log (give the .jsonl or .jsonl.gz in it)"
            ) from err
        except OSError as err:
            raise LogFormatError(self.name, 0, f"cannot open ({err.strerror or err})") from err


class SerialSource:
    """Lines from a serial port, until the port closes or the user stops the run."""

    def __init__(self, device: str, baud: int) -> None:
        self.device, self.baud = device, baud
        self.name = f"serial:{device}@{baud}"

    def lines(self) -> Iterator[bytes | LineFault]:
        """Raises SourceError if the port cannot be opened or fails while being read."""
        import serial  # pyserial; imported here so file runs never need a port

        try:
            port = serial.Serial(self.device, self.baud, timeout=1.0)
        except (serial.SerialException, ValueError) as err:
            raise SourceError(
                f"{self.name}: cannot open the port ({err}); check the device path, that it is "
                "plugged in, that no other program holds it and that you may read it"
            ) from err
        splitter = _LineSplitter()
        with port:
            for chunk in self._chunks(port):
                yield from splitter.feed(chunk)
        yield from splitter.end()

    def _chunks(self, port: Any) -> Iterator[bytes]:
        import serial

        try:
            while port.is_open:
                chunk = port.read(port.in_waiting or 1)  # waits up to the timeout for a byte
                if chunk:
                    yield chunk
        except serial.SerialException as err:
            raise SourceError(
                f"{self.name}: the port failed while reading ({err}); the device was "
                "unplugged or another program took the port. The records read so far were used."
            ) from err


def open_source(spec: str) -> LineSource:
    """A source from a path or a `serial://DEVICE?baud=N` URL."""
    if spec.startswith("serial://"):
        url = urlparse(spec)
        baud = parse_qs(url.query).get("baud", ["115200"])[0]
        if not baud.isdigit():
            raise SourceError(f"{spec}: the baud rate must be a whole number, got '{baud}'")
        return SerialSource(url.path, int(baud))
    return FileSource(Path(spec))
