"""`fgloc survey`: anchors located from the ranges they measure between each other
(`fgloc.estimator.survey`), and `track` / `smooth` started from such a survey.

The ranges between anchors come from `range` records whose two ends are both anchors (ids of
the log's `anchor` records, or the two ends of its `twr_overheard` exchanges) and from every
overheard exchange itself: its initiator and responder measure their own double-sided
two-way range (`rho_from_exchange`, PnPLoc's anchors do this all the time). An exchange
heard by several tags is counted once. The log is streamed: memory is the table's, bounded
per pair."""

from __future__ import annotations

import gzip
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.core.limits import DEFAULT_LIMITS, PlausibilityLimits
from fgloc.core.records import Anchor, Range, Record, TwrOverheard
from fgloc.estimator.pairranges import RangeTable
from fgloc.estimator.survey import KnownPoint, Survey, SurveyConfig, survey_anchors
from fgloc.io.logformat import ReadReport, iter_records, read_log, record_line
from fgloc.io.sources import open_source
from fgloc.systems.pnploc.overheard import C_MPS, check_exchange, rho_from_exchange

RECENT_EXCHANGES = 4096  # an exchange seen again within this many is the same one
MAX_PAIRS = 100_000  # pairs of anchors kept (each a bounded sample); more are counted, dropped
MOVED_WARN_M = 1.0  # `with_anchors`: a surveyed anchor this far from the log's is said


@dataclass
class AnchorRanges:
    """What a log holds for a survey: the ranges between anchors and its anchor records."""

    table: RangeTable = field(default_factory=RangeTable)
    anchors: dict[str, Anchor] = field(default_factory=dict)
    exchange_ends: set[str] = field(default_factory=set)
    counts: dict[str, int] = field(default_factory=dict)

    def count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def is_anchor(self, node: str) -> bool:
        return node in self.anchors or node in self.exchange_ends

    def anchor_ids(self) -> set[str]:
        return set(self.anchors) | self.exchange_ends


def gather(records: Iterable[Record]) -> AnchorRanges:
    """The ranges between anchors in `records` (a stream; read once)."""
    out = AnchorRanges()
    recent: deque[tuple[str, str, float, float, float, float]] = deque()
    seen: set[tuple[str, str, float, float, float, float]] = set()
    for rec in records:
        if isinstance(rec, Anchor):
            if rec.id in out.anchors:
                out.count("anchor records repeated (the first kept)")
            out.anchors.setdefault(rec.id, rec)
        elif isinstance(rec, Range):
            # a range counts once both its ends are known as anchors (by their records or
            # exchanges before it): a tag's or a UAV's ranges are not kept
            if not (out.is_anchor(rec.a) and out.is_anchor(rec.b)):
                continue
            if _room(out, rec.a, rec.b) and out.table.add(rec.a, rec.b, rec.range):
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
            rho_m = C_MPS * rho_from_exchange(rec.ra, rec.da, rec.rb, rec.db)
            if _room(out, rec.a, rec.b) and out.table.add(rec.a, rec.b, rho_m):
                out.count("exchanges")
    return out


def _room(out: AnchorRanges, a: str, b: str) -> bool:
    """Whether the table keeps a range of this pair (one it has, or room for a new one)."""
    if out.table.has(a, b) or out.table.size < MAX_PAIRS:
        return True
    out.count(f"ranges of pairs beyond the first {MAX_PAIRS:,} (dropped)")
    return False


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
    limits: PlausibilityLimits = DEFAULT_LIMITS,
) -> tuple[Survey, AnchorRanges, ReadReport]:
    """`survey_records` of a log file, streamed, with its read report (`limits`: the
    reader's plausibility bands, a configuration's `limits`)."""
    source = open_source(str(path))
    report = ReadReport(source=source.name)
    lines = iter_records(source.lines(), report, strict=strict, limits=limits)
    try:
        survey, gathered = survey_records(lines, known, frame, config, heights)
    except ConfigError as err:
        if report.bad:
            raise ConfigError(f"{err}{bad_lines_said(report)}") from err
        raise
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


def encode_anchors(survey: Survey, gz: bool = False) -> bytes:
    """The survey's anchor records as a log file's bytes (gzipped: `gz`)."""
    text = "".join(record_line(rec) for rec in anchor_records(survey)).encode()
    return gzip.compress(text, mtime=0) if gz else text


def read_anchors(path: str | Path, strict: bool = False) -> tuple[dict[str, Anchor], ReadReport]:
    """The anchor records of a file (a survey's `--out`) and its read report (bad lines
    skipped and counted; `strict`: the first is a `LogFormatError`); a `ConfigError` if it
    has no anchor record."""
    records, report = read_log(path, strict=strict)
    anchors = {r.id: r for r in records if isinstance(r, Anchor)}
    if not anchors:
        raise ConfigError(f"{path}: no anchor records{bad_lines_said(report)}")
    return anchors, report


def bad_lines_said(report: ReadReport) -> str:
    """`, N bad lines skipped (the first at line L: why)` where a read skipped any: for a
    one-line message (`ReadReport.summary` is the report in full)."""
    if not report.bad:
        return ""
    first = report.first_bad[0] if report.first_bad else None
    where = f" (the first at line {first.line_no}: {first.reason})" if first else ""
    return f", {report.bad} bad lines skipped{where}"


def with_anchors(
    records: Iterable[Record],
    anchors: Mapping[str, Anchor],
    warn: Callable[[str], None] = lambda _: None,
) -> Iterator[Record]:
    """`records` with `anchors` in place of the log's anchor records of the same ids (the
    others kept), `anchors` first. `warn` hears of a surveyed anchor more than `MOVED_WARN_M`
    from the log's record of it, and, at the end, of a file none of whose ids the log
    names (an anchor record, or either end of a range or exchange)."""
    yield from (anchors[name] for name in sorted(anchors))
    named = False
    for rec in records:
        if isinstance(rec, Anchor) and rec.id in anchors:
            named = True
            moved = float(np.linalg.norm(np.subtract(anchors[rec.id].xyz, rec.xyz)))
            if moved > MOVED_WARN_M:
                warn(f"anchor {rec.id}: the survey puts it {moved:.2f} m from the log's record")
            continue
        if not named and isinstance(rec, Range | TwrOverheard):
            named = rec.a in anchors or rec.b in anchors
        yield rec
    if not named:
        warn("none of the surveyed anchors' ids is in the log: its own anchors are used")


def anchor_errors(survey: Survey, truth: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each surveyed anchor's error (estimate minus truth, m) where the truth is known."""
    return {
        name: a.xyz - np.asarray(truth[name], dtype=float)
        for name, a in survey.anchors.items()
        if name in truth
    }
