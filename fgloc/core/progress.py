"""Progress of a long run on stderr: a bar on a terminal, plain lines anywhere else.

A bar redraws itself with carriage returns, which a log file or a CI job keeps as thousands of
lines (megabytes for a 30-minute log). When stderr is not a terminal the progress is one plain
line every 10 % or every 10 s of wall time, whichever comes first:

    smoothing: 45 % (123,000 of 270,000 records, 38 s)
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import IO, Protocol

EVERY_S = 10.0  # a plain line at least this often (wall time) while the run moves
EVERY_SHARE = 0.1  # and at every tenth of the work
_PLAIN = {"rec": ("smoothing", "records"), "log": ("smoothing", "logs")}  # unit: label, word


class Progress(Protocol):
    def update(self, n: int = 1) -> object: ...

    def __enter__(self) -> Progress: ...

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> object: ...


def progress_bar(
    total: int,
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    desc: str | None = None,
    file: IO[str] | None = None,
) -> Progress:
    """A tqdm bar on a terminal (tqdm's own arguments, so that `from fgloc.core.progress import
    progress_bar as tqdm` is the whole change for a caller); plain periodic lines on any
    other stderr; nothing if `disable`."""
    stream = sys.stderr if file is None else file
    if not disable and not _is_terminal(stream):
        label, word = _PLAIN.get(unit, ("progress", unit))
        return PlainProgress(total, word, desc or label, stream)
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, disable=disable, leave=leave, desc=desc, file=stream)


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


class PlainProgress:
    """Progress as whole lines: every EVERY_SHARE of `total` or EVERY_S seconds, and once
    at the end; never a carriage return."""

    def __init__(self, total: int, unit: str, label: str, stream: IO[str]) -> None:
        self.total, self.unit, self.label, self.stream = total, unit, label, stream
        self.done = 0
        self._start = self._last_t = time.monotonic()
        self._last_done = 0
        self._next_share = EVERY_SHARE

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        share = self.done / self.total if self.total > 0 else 1.0
        if share >= self._next_share or now - self._last_t >= EVERY_S:
            self._line(now)
            while self._next_share <= share:
                self._next_share += EVERY_SHARE

    def _line(self, now: float) -> None:
        pct = 100.0 * self.done / self.total if self.total > 0 else 100.0
        self.stream.write(
            f"{self.label}: {pct:.0f} % ({self.done:,} of {self.total:,} {self.unit}, "
            f"{now - self._start:.0f} s)\n"
        )
        self.stream.flush()
        self._last_t, self._last_done = now, self.done

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self.done != self._last_done:
            self._line(time.monotonic())
