"""The links: a device path or any pyserial URL, read by one thread each, every event put in
one sequence under one lock (so its seq order is its arrival order) and captured at once.

A source spec is a device path (`/dev/ttyACM0`), `serial:///dev/ttyUSB0?baud=N` (as the log
reader always took), or a pyserial URL (`socket://host:port`, `rfc2217://host:port`,
`loop://`). fgloc's own query options, `baud=N` and `protocol=P`, are taken off before the URL
goes to pyserial. The first open happens before anything starts: a port that does not exist,
is busy (held exclusively by another program) or refuses is a `PortError` (exit code 2).
Later failures are the link misbehaving: the thread notes the gap, retries with back-off
(50 ms doubling to `MAX_BACKOFF_S`), and on its return resends the protocol's start bytes.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlparse

from fgloc.core.errors import FglocError
from fgloc.io.live.capture import EVENT, RX, TX, CaptureWriter, Frame

MAX_BACKOFF_S = 0.8
READ_TIMEOUT_S = 0.01
SHELL_WAKE_S = 0.3  # after the two carriage returns, before the stream command


class PortError(FglocError):
    """A port that does not exist, is busy or refuses the connection."""

    exit_code = 2


@dataclass(frozen=True)
class PortSpec:
    """Where a source is: what pyserial opens, at which baud rate, and its protocol if the
    spec named one."""

    spec: str
    url: str
    baud: int
    protocol: str | None = None

    @property
    def is_device(self) -> bool:
        return "://" not in self.url


def parse_port_spec(spec: str, default_baud: int = 115200) -> PortSpec:
    """`/dev/ttyX`, `serial:///dev/ttyX?baud=N` or a pyserial URL, with fgloc's options."""
    url = urlparse(spec)
    query = parse_qsl(url.query, keep_blank_values=True)
    own = {k: v for k, v in query if k in ("baud", "protocol")}
    rest = [(k, v) for k, v in query if k not in ("baud", "protocol")]
    baud_text = own.get("baud", str(default_baud))
    if not baud_text.isdigit() or int(baud_text) <= 0:
        raise PortError(f"{spec}: the baud rate must be a whole number, got '{baud_text}'")
    if url.scheme == "serial":
        target = url.path
    elif url.scheme:
        target = url._replace(query=urlencode(rest)).geturl()
    else:
        target = spec.split("?")[0]
    return PortSpec(spec, target, int(baud_text), own.get("protocol"))


def _keeping_serial() -> Any:
    """pyserial's port class, made not to flush its input when it opens: bytes the device
    sent between its return and fgloc reopening it are received, not thrown away."""
    import serial

    class KeepInputSerial(serial.Serial):
        def _reset_input_buffer(self) -> None:
            return None

    return KeepInputSerial


def open_port(port: PortSpec) -> Any:
    """The open pyserial port; PortError (one line) if it cannot be opened. A device port
    is opened exclusively and without flushing what the kernel holds for it."""
    import serial

    try:
        if port.is_device:
            return _keeping_serial()(port.url, port.baud, timeout=READ_TIMEOUT_S, exclusive=True)
        return serial.serial_for_url(port.url, port.baud, timeout=READ_TIMEOUT_S)
    except (serial.SerialException, ValueError, OSError) as err:
        text = str(err)
        why = (
            "busy (another program holds it)"
            if "lock" in text.lower() or "busy" in text.lower()
            else f"cannot be opened ({text})"
        )
        raise PortError(
            f"{port.spec}: the port {why}; check the path or address, that the device is "
            "plugged in, that no other program holds it and that you may read it"
        ) from err


def _streaming(data: bytes) -> bool:
    """Whether a DWM1001 shell is already printing distances."""
    return b"DIST," in data or b"\nPOS," in data


class Sequencer:
    """One sequence of every source's events: seq and arrival time taken under one lock, the
    frame captured, then queued for the main thread."""

    def __init__(self, captures: list[CaptureWriter]) -> None:
        self.captures = captures
        self.cond = threading.Condition()
        self.queue: deque[Frame] = deque()
        self.seq = 0

    def put(self, source: int, kind: int, data: bytes) -> None:
        with self.cond:
            self.seq += 1
            frame = Frame(self.seq, time.time(), kind, data, source)
            self.captures[source].append(frame)
            self.queue.append(frame)
            self.cond.notify()

    def get(self, deadline: float | None) -> Frame | None:
        """The next frame, or None once the host clock has passed `deadline` with none
        queued: then every later frame's time is past the deadline too."""
        with self.cond:
            while not self.queue:
                now = time.time()
                if deadline is not None and now >= deadline:
                    return None
                self.cond.wait(None if deadline is None else deadline - now)
            return self.queue.popleft()


class Link(threading.Thread):
    """Reads one port until stopped, reconnecting with back-off when it fails."""

    def __init__(
        self,
        index: int,
        port: PortSpec,
        first: Any,
        seq: Sequencer,
        start_bytes: bytes,
        stream_bytes: bytes,
        poll: tuple[bytes, float],
        opener: Callable[[PortSpec], Any] = open_port,
    ) -> None:
        super().__init__(name=f"fgloc-link-{index}", daemon=True)
        self.index, self.port, self.conn, self.seq = index, port, first, seq
        self.start_bytes, self.stream_bytes, self.poll = start_bytes, stream_bytes, poll
        self.opener = opener
        self.stop_event = threading.Event()

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> None:
        backoff, down_since = 0.05, None
        while not self.stop_event.is_set():
            if self.conn is None:
                try:
                    self.conn = self.opener(self.port)
                except PortError:
                    self.stop_event.wait(backoff)
                    backoff = min(2 * backoff, MAX_BACKOFF_S)
                    continue
                gap = time.time() - down_since if down_since is not None else 0.0
                self._event({"link": "up", "gap_s": round(gap, 3)})
                backoff, down_since = 0.05, None
            try:
                self._serve(self.conn)
            except Exception as err:
                down_since = time.time()
                self._event({"link": "down", "reason": f"{type(err).__name__}: {err}"[:200]})
                self._close()
        self._close()

    def _serve(self, conn: Any) -> None:
        self._send(conn, self.start_bytes)
        # the shell's `lec` toggles the stream: not sent to a device already streaming (a
        # network bridge that dropped and came back while the device went on)
        if self.stream_bytes and not _streaming(self._read_for(conn, SHELL_WAKE_S)):
            self._send(conn, self.stream_bytes)
        request, period = self.poll
        next_poll = time.monotonic()
        while not self.stop_event.is_set():
            if request and time.monotonic() >= next_poll:
                self._send(conn, request)
                next_poll += period
                if next_poll < time.monotonic():
                    next_poll = time.monotonic() + period
            chunk = conn.read(conn.in_waiting or 1)
            if chunk:
                self.seq.put(self.index, RX, chunk)

    def _read_for(self, conn: Any, seconds: float) -> bytes:
        end, got = time.monotonic() + seconds, bytearray()
        while time.monotonic() < end and not self.stop_event.is_set():
            chunk = conn.read(conn.in_waiting or 1)
            if chunk:
                self.seq.put(self.index, RX, chunk)
                got += chunk
        return bytes(got)

    def _send(self, conn: Any, data: bytes) -> None:
        if data:
            conn.write(data)
            self.seq.put(self.index, TX, data)

    def _event(self, doc: dict[str, Any]) -> None:
        self.seq.put(self.index, EVENT, json.dumps(doc).encode())

    def _close(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(Exception):  # closing a dead port may fail too
                conn.close()
