"""The benchmark harness: scenarios (profile x seed) x methods -> one result per cell, and the
one table printer every benchmark prints its rows with.

`grid` runs each method over each (profile, seed) scenario, simulated once, in the order the
benchmarks report them (profiles, then seeds, then methods); `pooled` adds every seed's run
into one row per profile. `table` lays rows out in fixed-width columns (`Col`: a heading, a
width, how a value is written) under an optional title, an optional line of column groups and
a rule, or as a Markdown table (`markdown=True`); `None` in a row prints as `-`. A
benchmark's `format_*` says only which columns it has and what goes in them. `track_joint` is
the online run several benchmarks score, `class_scores` what their tables show per class of
node.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Record
from fgloc.core.results import RoundResult
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.rounds import drive
from fgloc.eval.metrics import CHI2_95, EvalResult
from fgloc.pipeline.loop import make_tracker

P = TypeVar("P")  # a profile: a radio profile's name, a (space, radio) pair...
S = TypeVar("S")  # what a profile and a seed simulate to
R = TypeVar("R")  # what a method gives on one scenario


@dataclass(frozen=True)
class Cell(Generic[P, S, R]):
    """One method on one scenario: the profile, the seed, the simulation and the result."""

    profile: P
    seed: int
    method: str
    sim: S
    result: R


def grid(
    profiles: Sequence[P],
    seeds: Sequence[int],
    methods: Sequence[str],
    simulate: Callable[[P, int], S],
    run: Callable[[str, S], R],
) -> Iterator[Cell[P, S, R]]:
    """Every method on every (profile, seed) scenario; each scenario simulated once, before
    its methods run. Lazy: a caller can log each cell as it comes."""
    for profile in profiles:
        for seed in seeds:
            sim = simulate(profile, seed)
            for method in methods:
                yield Cell(profile, seed, method, sim, run(method, sim))


T = TypeVar("T")  # a row that pools seeds


def pooled(
    profiles: Sequence[P],
    seeds: Sequence[int],
    row: Callable[[P], T],
    add: Callable[[T, int], None],
) -> list[T]:
    """One row per profile (`row` makes it), every seed's run added into it (`add`), in
    profile then seed order: the benchmarks that pool seeds into one row per profile."""
    rows = []
    for profile in profiles:
        pooled_row = row(profile)
        for seed in seeds:
            add(pooled_row, seed)
        rows.append(pooled_row)
    return rows


def track_joint(
    records: Iterable[Record],
    config: EstimatorConfig,
    each_round: Callable[[OnlineTracker, RoundResult], None] | None = None,
) -> tuple[list[Estimate], OnlineTracker]:
    """The joint graph's online tracker over the log, round by round (whatever engine
    `config` names): every estimate, and the tracker (its status, its events).
    `each_round`, if given, sees the tracker after every round (what it reports as it goes)."""
    online = config.online.model_copy(update={"engine": "joint"})
    tracker = make_tracker(config.model_copy(update={"online": online}))
    assert isinstance(tracker, OnlineTracker)
    estimates: list[Estimate] = []
    for _, result, _ in drive(tracker.update, records, config.online.round_period_s):
        estimates += result.estimates
        if each_round is not None:
            each_round(tracker, result)
    return estimates, tracker


Format = str | Callable[[Any], str]


@dataclass(frozen=True)
class Col:
    """A column: its heading, its width (0: as wide as its text), how a value is written (a
    format spec such as `.2f`, or a function to the text), alignment (`>` right, `<` left),
    the text between it and the column before, and the group it belongs to (a line above the
    headings spans each run of columns of one group)."""

    head: str
    width: int = 0
    fmt: Format = ""
    align: str = ">"
    before: str = ""
    group: str = ""

    def text(self, value: object) -> str:
        if value is None:
            shown = "-"
        elif isinstance(value, str):
            shown = value
        elif isinstance(self.fmt, str):
            shown = format(value, self.fmt)
        else:
            shown = self.fmt(value)
        return f"{self.before}{shown:{self.align}{self.width}}"


def table(
    columns: Sequence[Col],
    rows: Sequence[Sequence[object]],
    title: Sequence[str] = (),
    notes: Sequence[str] = (),
    rule: bool = True,
    rule_extra: int = 0,
    markdown: bool = False,
) -> str:
    """The rows (one value per column) under the title lines and the headings, then the
    notes. Fixed width: a group line where columns have groups, a rule of `-` as long as the
    headings (plus `rule_extra`) when `rule`. Markdown: `| a | b |` lines under `|---|`."""
    if markdown:
        body = [_markdown([c.head for c in columns]), "|---" * len(columns) + "|"]
        body += [_markdown([_plain(v) for v in row]) for row in rows]
        return "\n".join([*title, *body, *notes])
    head = "".join(f"{c.before}{c.head:{c.align}{c.width}}" for c in columns)
    lines = [*title]
    if any(c.group for c in columns):
        lines.append(_group_line(columns))
    lines.append(head)
    if rule:
        lines.append("-" * (len(head) + rule_extra))
    for row in rows:
        if len(row) != len(columns):
            raise ValueError(f"a row of {len(row)} values for {len(columns)} columns")
        lines.append("".join(c.text(v) for c, v in zip(columns, row, strict=True)))
    return "\n".join([*lines, *notes])


def _group_line(columns: Sequence[Col]) -> str:
    """Each run of columns of one group under its name, centred in dashes."""
    out, k = "", 0
    while k < len(columns):
        group, first = columns[k].group, columns[k]
        span = [first]
        while group and k + len(span) < len(columns) and columns[k + len(span)].group == group:
            span.append(columns[k + len(span)])
        width = sum(c.width for c in span) + sum(len(c.before) for c in span[1:])
        label = f" {group} " if group else ""
        out += " " * len(first.before) + f"{label:{'-' if group else ' '}^{width}}"
        k += len(span)
    return out.rstrip()


def _plain(value: object) -> str:
    return "-" if value is None else str(value)


def _markdown(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


# ---------------------------------------------------------------------------------------------
# what several tables show per class of node


def class_scores(
    result: EvalResult, classes: Mapping[str, Sequence[str]]
) -> tuple[dict[str, float], dict[str, float]]:
    """Per class (its groups pooled; classes with no estimate left out): the horizontal
    median error (m) and the share of estimates inside their 95 % ellipse."""
    median, in95 = {}, {}
    for name, groups in classes.items():
        errs = [result.errors_h[g] for g in groups if g in result.errors_h]
        nees = [result.nees_h[g] for g in groups if g in result.nees_h]
        if errs:
            median[name] = float(np.median(np.concatenate(errs)))
            in95[name] = float(np.mean(np.concatenate(nees) < CHI2_95[2]))
    return median, in95


def median_in95(median: float, in95: float, digits: int) -> str:
    """A class's cell: `median / in95 %`, the median in `digits + 5` characters."""
    return f"{median:>{digits + 5}.{digits}f}/{100 * in95:>4.0f}%"
