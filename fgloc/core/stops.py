"""Stops on request (Ctrl-C, SIGTERM): the first signal starts the stop, later ones are noted.

`on_signal` is the handler the CLI installs for SIGINT and SIGTERM. The first signal raises
the typed `Interrupted` (exit code 128 + its number) where the run is, so the pipeline's
`finally` blocks write what was computed; a second or third signal while they do must not
abort that flush, so every later one is only counted. Inside `held()` (a final flush, a live
run that stops itself) the first signal is noted too, and raised when the block ends.
Python runs the handler in the main thread between bytecodes, so a write already under way
finishes first, and the outputs stay valid to their last complete record.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from fgloc.core.errors import Interrupted


@dataclass
class _Stop:
    first: int | None = None  # the signal that started the stop
    later: int = 0  # signals after it, noted only
    raised: bool = False  # the typed stop has been raised for `first`
    holding: int = 0  # depth of `held()` blocks
    finished: bool = False  # the command has returned: a signal changes nothing any more


_stop = _Stop()


def interrupted(signum: int) -> Interrupted:
    """The typed stop of a signal, with the words the CLI prints."""
    if signum == signal.SIGINT:
        return Interrupted("interrupted (Ctrl-C)", signum)
    try:
        name = signal.Signals(signum).name
    except ValueError:
        name = f"signal {signum}"
    return Interrupted(f"stopped by {name}", signum)


def on_signal(signum: int, frame: object) -> None:
    """The handler of SIGINT and SIGTERM (see the module's docstring)."""
    if _stop.finished:
        return
    if _stop.first is not None:
        _stop.later += 1
        os.write(2, b"fgloc: stopping: writing the results so far\n")  # async-signal-safe
        return
    _stop.first = signum
    if _stop.holding == 0:
        _stop.raised = True
        raise interrupted(signum)


def requested() -> int | None:
    """The signal that asked the run to stop, if one did."""
    return _stop.first


def raise_if_requested() -> None:
    """A stop asked for in a held block, raised now (once)."""
    if _stop.first is not None and not _stop.raised:
        _stop.raised = True
        raise interrupted(_stop.first)


@contextmanager
def held() -> Iterator[None]:
    """Signals in this block are noted, not raised; a first one is raised when it ends
    (unless the block is already ending with an exception of its own)."""
    _stop.holding += 1
    try:
        yield
    finally:
        _stop.holding -= 1
    if _stop.holding == 0:
        raise_if_requested()


def finish() -> None:
    """The command has returned, its outputs written: later signals are ignored, also while
    Python shuts down (which would otherwise reset the handlers and die of the signal)."""
    _stop.finished = True
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def reset() -> None:
    """Forget earlier signals (a new run in the same process, e.g. a test)."""
    _stop.first, _stop.later, _stop.raised, _stop.holding = None, 0, False, 0
    _stop.finished = False
