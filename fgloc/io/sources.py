"""Where measurement lines come from: a log file (`.jsonl`, `.jsonl.gz`) or a serial port
(`serial:///dev/ttyUSB0?baud=115200`, one JSON record per line from a device or gateway).
One small protocol and a factory, so a new source is one new class."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol
from urllib.parse import parse_qs, urlparse

from fgloc.errors import LogFormatError
from fgloc.logformat import open_text


class LineSource(Protocol):
    name: str

    def lines(self) -> Iterator[str]:
        """Text lines, one record each, as they arrive."""
        ...


class FileSource:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.name = str(path)

    def lines(self) -> Iterator[str]:
        if not self.path.exists():
            raise LogFormatError(self.name, 0, "no such file")
        try:
            with open_text(self.path) as stream:
                yield from stream
        except (OSError, EOFError, UnicodeDecodeError) as err:
            raise LogFormatError(self.name, 0, f"unreadable ({err})") from err


class SerialSource:
    """Lines from a serial port, until the port closes or the user stops the run."""

    def __init__(self, device: str, baud: int) -> None:
        self.device, self.baud = device, baud
        self.name = f"serial:{device}@{baud}"

    def lines(self) -> Iterator[str]:
        import serial  # pyserial; imported here so file runs never need a port

        try:
            port = serial.Serial(self.device, self.baud, timeout=1.0)
        except serial.SerialException as err:
            raise LogFormatError(self.name, 0, f"cannot open the port ({err})") from err
        with port:
            while port.is_open:
                raw = port.readline()
                if raw:
                    yield raw.decode("utf-8", errors="replace")


def open_source(spec: str) -> LineSource:
    """A source from a path or a `serial://` URL."""
    if spec.startswith("serial://"):
        url = urlparse(spec)
        baud = int(parse_qs(url.query).get("baud", ["115200"])[0])
        return SerialSource(url.path, baud)
    return FileSource(Path(spec))
