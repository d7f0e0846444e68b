"""Lists of whole numbers as people type them (`1-5`, `1,2`, `1-3,7`): the parsers behind
the command line's `--seeds`, `--workers` and `--nodes` and the benchmarks' own entries."""

from __future__ import annotations

MAX_LIST = 1_000  # values in one comma list or seed range


def _whole(item: str, what: str) -> int:
    try:
        return int(item.strip())
    except ValueError:
        raise ValueError(f"{item.strip()!r} is not a whole number ({what})") from None


def seeds_from(text: str) -> list[int]:
    """Seeds from 'first-last', one number, or a comma list of both ('1-3,7'), each range
    running upwards; at most MAX_LIST seeds. Raises ValueError saying what is wrong."""
    seeds: list[int] = []
    what = "seeds are FIRST-LAST, N or a comma list of them"
    for item in text.split(","):
        if item.strip().startswith("-"):
            raise ValueError(f"{item.strip()!r}: seeds are 0 or more ({what})")
        first, dash, last = item.strip().partition("-")
        lo = _whole(first, what)
        hi = _whole(last, what) if dash else lo
        if hi < lo:
            raise ValueError(f"the range {item.strip()!r} runs backwards (did you mean {hi}-{lo}?)")
        if len(seeds) + hi - lo + 1 > MAX_LIST:
            raise ValueError(f"{text!r} is more than {MAX_LIST} seeds")
        seeds += range(lo, hi + 1)
    return seeds


def counts_from(text: str) -> list[int]:
    """A comma list of positive whole numbers (worker counts, node counts, sizes). Raises
    ValueError saying what is wrong."""
    items = [s for s in text.split(",") if s.strip()]
    if not items:
        raise ValueError("give at least one number, e.g. 1,2")
    if len(items) > MAX_LIST:
        raise ValueError(f"more than {MAX_LIST} numbers")
    counts = [_whole(s, "a comma list of counts, e.g. 1,2") for s in items]
    for n in counts:
        if n < 1:
            raise ValueError(f"{n} is not a count: each must be 1 or more")
    return counts
