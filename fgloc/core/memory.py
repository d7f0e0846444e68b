"""Keeping a long run's memory flat: a bounded sample of per-round numbers, and handing
freed heap back to the system.

GTSAM's QR updates free what they allocate, but glibc keeps the freed pages, so the
resident size of a long run climbs by tens of MiB without a leak. `release_free_heap`
asks glibc to return them (a no-op where there is no glibc).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import random
from functools import lru_cache


class Reservoir:
    """A uniform sample of at most `size` values from a stream of any length (Vitter's
    algorithm R), for percentiles of a run's round latencies in bounded memory."""

    def __init__(self, size: int = 20_000, seed: int = 0) -> None:
        self.size = size
        self.count = 0
        self.values: list[float] = []
        self._rng = random.Random(seed)

    def add(self, value: float) -> None:
        self.count += 1
        if len(self.values) < self.size:
            self.values.append(value)
            return
        j = self._rng.randrange(self.count)
        if j < self.size:
            self.values[j] = value

    def __len__(self) -> int:
        return len(self.values)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.values)


@lru_cache(maxsize=1)
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def release_free_heap() -> bool:
    """Return freed heap pages to the system; True where glibc did so."""
    libc = _libc()
    if libc is None:
        return False
    return bool(libc.malloc_trim(0))
