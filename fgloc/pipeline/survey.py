"""`fgloc survey`: anchors located from the ranges they measure between each other
(`fgloc.estimator.survey`), and `track` / `smooth` started from such a survey.

The ranges between anchors come from `range` records whose two ends are both anchors (ids of
the log's `anchor` records, or the two ends of its `twr_overheard` exchanges) and from every
overheard exchange itself: its initiator and responder measure their own double-sided
two-way range (`rho_from_exchange`, PnPLoc's anchors do this all the time). An exchange
heard by several tags is counted once. The log is streamed: memory is the table's, bounded
per pair."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Range, Record, TwrOverheard
from fgloc.estimator.pairranges import RangeTable
from fgloc.estimator.survey import KnownPoint, Survey, SurveyConfig, survey_anchors
from fgloc.io.logformat import ReadReport, iter_records, read_log
from fgloc.io.sources import open_source
from fgloc.systems.pnploc.overheard import C_MPS, check_exchange, rho_from_exchange

RECENT_EXCHANGES = 4096  # an exchange seen again within this many is the same one


@dataclass
class AnchorRanges:
    """What a log holds for a survey: the ranges between anchors and its anchor records."""

    table: RangeTable = field(default_factory=RangeTable)
    anchors: dict[str, Anchor] = field(default_factory=dict)
    exchange_ends: set[str] = field(default_factory=set)
    counts: dict[str, int] = field(default_factory=dict)

    def count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def anchor_ids(self) -> set[str]:
        return set(self.anchors) | self.exchange_ends


def gather(records: Iterable[Record]) -> AnchorRanges:
    """The ranges between anchors in `records` (a stream; read once)."""
    out = AnchorRanges()
    recent: deque[tuple[str, str, float, float, float, float]] = deque()
    seen: set[tuple[str, str, float, float, float, float]] = set()
    for rec in records:
        if isinstance(rec, Anchor):
            out.anchors.setdefault(rec.id, rec)
        elif isinstance(rec, Range):
            if out.table.add(rec.a, rec.b, rec.range):
                out.count("range records")
        elif isinstance(rec, TwrOverheard):
            out.exchange_ends.update((rec.a, rec.b))
            key = (rec.a, rec.b, rec.ra, rec.da, rec.rb, rec.db)
            if key in seen:
                out.count("exchanges heard again")
                continue
            if check_exchange(rec) is not None:
                out.count("exchanges that cannot be one (skipped)")
                continue
            seen.add(key)
            recent.append(key)
            if len(recent) > RECENT_EXCHANGES:
                seen.discard(recent.popleft())
            if out.table.add(
                rec.a, rec.b, C_MPS * rho_from_exchange(rec.ra, rec.da, rec.rb, rec.db)
            ):
                out.count("exchanges")
    return out


def known_points(gathered: AnchorRanges, ids: Iterable[str]) -> dict[str, KnownPoint]:
    """The named anchors at their logged positions (and sigmas); a `ConfigError` names one
    the log does not place."""
    known = {}
    for name in ids:
        rec = gathered.anchors.get(name)
        if rec is None:
            have = ", ".join(sorted(gathered.anchors)) or "none"
            raise ConfigError(
                f"known anchor {name!r} has no anchor record in the log (it has: {have})"
            )
        known[name] = KnownPoint(tuple(float(v) for v in rec.xyz), rec.sigma)  # type: ignore[arg-type]
    return known


def survey_records(
    records: Iterable[Record],
    known: Iterable[str] = (),
    frame: tuple[str, str, str] | None = None,
    config: SurveyConfig | None = None,
    heights: bool = False,
) -> tuple[Survey, AnchorRanges]:
    """Survey the anchors of a record stream: given `known` anchor ids (their logged
    positions hold) or a declared `frame` (origin, +x, xy plane); `heights`: every other
    anchor's logged height holds too (measured, to `height_sigma_m`), its x and y free."""
    known = list(known)
    if frame is not None and known:
        raise ConfigError("give known anchors or a frame, not both")
    gathered = gather(records)
    ids = gathered.anchor_ids()
    mixture = (config or SurveyConfig()).pair_levels == "mixture"
    pairs = gathered.table.pairs(among=ids, mixture=mixture)
    if not pairs:
        raise ConfigError("the log has no ranges between anchors: nothing to survey from")
    points = known_points(gathered, known)
    z = {m: float(a.xyz[2]) for m, a in gathered.anchors.items() if m not in points}
    return survey_anchors(pairs, points, frame, config, z if heights else None), gathered


def survey_log(
    path: str | Path,
    known: Iterable[str] = (),
    frame: tuple[str, str, str] | None = None,
    strict: bool = False,
    config: SurveyConfig | None = None,
    heights: bool = False,
) -> tuple[Survey, AnchorRanges, ReadReport]:
    """`survey_records` of a log file, streamed, with its read report."""
    source = open_source(str(path))
    report = ReadReport(source=source.name)
    survey, gathered = survey_records(
        iter_records(source.lines(), report, strict=strict), known, frame, config, heights
    )
    return survey, gathered, report


def anchor_records(survey: Survey) -> list[Anchor]:
    """The survey as `anchor` records: `sigma` the largest standard deviation of the
    position, and (extensions, docs/log-format.md) its covariance `cov`, `known`,
    `determined` and `links`."""
    out = []
    for name, a in sorted(survey.anchors.items()):
        extra = {
            "cov": [[round(float(v), 9) for v in row] for row in a.cov],
            "known": a.known,
            "determined": a.determined,
            "links": a.links,
        }
        xyz = tuple(round(float(v), 6) for v in a.xyz)
        out.append(Anchor(name, xyz, round(a.sigma_m, 6), extra))  # type: ignore[arg-type]
    return out


def read_anchors(path: str | Path, strict: bool = False) -> tuple[dict[str, Anchor], ReadReport]:
    """The anchor records of a file (a survey's `--out`) and its read report (bad lines
    skipped and counted; `strict`: the first is a `LogFormatError`); a `ConfigError` if it
    has no anchor record."""
    records, report = read_log(path, strict=strict)
    anchors = {r.id: r for r in records if isinstance(r, Anchor)}
    if not anchors:
        raise ConfigError(f"{path}: no anchor records")
    return anchors, report


def with_anchors(records: Iterable[Record], anchors: Mapping[str, Anchor]) -> Iterator[Record]:
    """`records` with `anchors` in place of the log's anchor records of the same ids (the
    others kept), `anchors` first."""
    yield from (anchors[name] for name in sorted(anchors))
    for rec in records:
        if isinstance(rec, Anchor) and rec.id in anchors:
            continue
        yield rec


def anchor_errors(survey: Survey, truth: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each surveyed anchor's error (estimate minus truth, m) where the truth is known."""
    return {
        name: a.xyz - np.asarray(truth[name], dtype=float)
        for name, a in survey.anchors.items()
        if name in truth
    }
