"""Many tags at once (PnPLoc scales to any number of tags): a `TagFilter` per tag, in this
process or over worker processes (a tag's worker by a stable hash of its ID, anchors sent
to all). Tags are independent given the anchors, so the workers never talk to each other
and throughput grows with them until the coordinator's routing is the limit."""

from __future__ import annotations

import time
import zlib
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Altitude, Anchor, Estimate, Record, Tdoa, TwrOverheard, record_time
from fgloc.core.results import NodeStatus, RoundResult
from fgloc.estimator.graphpool import WorkerPipes
from fgloc.systems.pnploc.tag import TagFilter

TAG_RECORDS = (TwrOverheard, Tdoa, Altitude)


@dataclass
class FleetRound:
    estimates: list[Estimate]
    update_s: list[float] = field(default_factory=list)  # one per tag update


class TagWorker:
    """The tags of one process; `handle("round", records)` updates each tag heard."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.anchors: list[Anchor] = []
        self.tags: dict[str, TagFilter] = {}
        self.unused: dict[str, int] = defaultdict(int)
        self.known: dict[str, Anchor] = {}
        self.warnings_seen: dict[str, None] = {}

    def handle(self, kind: str, payload: Any) -> Any:
        if kind == "counts":
            return self.counts()
        if kind == "status":
            return [tag.status(payload) for tag in self.tags.values()]
        if kind == "warnings":
            tags = [w for tag in self.tags.values() for w in tag.warnings]
            return list(dict.fromkeys([*self.warnings_seen, *tags]))
        return self.round(payload)

    def round(self, records: Iterable[Record]) -> FleetRound:
        per_tag: dict[str, list[Record]] = defaultdict(list)
        for rec in records:
            if isinstance(rec, Anchor):
                if self._anchor(rec):
                    for tag in self.tags.values():
                        tag.update([rec])
            elif type(rec) in TAG_RECORDS:
                per_tag[tag_of(rec)].append(rec)
            else:
                self.unused[
                    f"unused: {type(rec).__name__.lower()} (the tag filter takes TDoAs)"
                ] += 1
        out = FleetRound([])
        for tag_id, recs in per_tag.items():
            if tag_id not in self.tags:
                self.tags[tag_id] = TagFilter({}, self.config, tag_id)
                self.tags[tag_id].update(self.anchors)
            tag = self.tags[tag_id]
            start = time.perf_counter()
            est = tag.update(recs)
            out.update_s.append(time.perf_counter() - start)
            if est is not None:
                out.estimates.append(est)
        return out

    def _anchor(self, rec: Anchor) -> bool:
        """A new anchor (True), or one told again: counted here once, its first position
        kept (as each tag keeps it)."""
        first = self.known.get(rec.id)
        if first is None:
            self.known[rec.id] = rec
            self.anchors.append(rec)
            return True
        moved = float(np.linalg.norm(np.subtract(rec.xyz, first.xyz)))
        same = moved <= 3.0 * self.config.anchor.exact_sigma_m
        self.unused[
            "anchor records repeated"
            if same
            else "anchor records conflicting (first definition kept)"
        ] += 1
        if not same:
            self.warnings_seen.setdefault(
                f"anchor '{rec.id}' redefined {moved:.2f} m from its first position; "
                "the first definition is kept",
                None,
            )
        return False

    def counts(self) -> dict[str, int]:
        total: dict[str, int] = defaultdict(int, self.unused)
        for tag in self.tags.values():
            for k, v in tag.counts.items():
                total[k] += v
        return dict(total)


class TagFleet:
    """Every tag's filter; `update` is one round. Also an online engine of `fgloc track`
    (`online.engine: tagfilter`): `update` gives the round as the trackers do, `round`
    also each tag update's time."""

    def __init__(self, config: EstimatorConfig, workers: int = 1) -> None:
        self.config = config
        self._local = TagWorker(config) if workers == 1 else None
        self._pool = WorkerPipes(TagWorker, [(config,)] * workers) if workers > 1 else None
        self._anchors: dict[str, np.ndarray] = {}
        self.now = -np.inf

    def update(self, records: list[Record], now: float | None = None) -> RoundResult:
        start = time.perf_counter()
        out = self.round(records)
        times = [t for r in records if (t := record_time(r)) is not None]
        self.now = max([self.now, *times] if now is None else [self.now, now])
        return RoundResult(self.now, out.estimates, latency_s=time.perf_counter() - start)

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return dict(self._anchors)

    def status(self) -> list[NodeStatus]:
        anchors = [NodeStatus(a, "anchor") for a in sorted(self._anchors)]
        now = self.now if np.isfinite(self.now) else None
        if self._local is not None:
            return anchors + self._local.handle("status", now)
        assert self._pool is not None
        answers = self._pool.ask({w: ("status", now) for w in range(len(self._pool))})
        tags = [s for a in answers.values() for s in a]
        return anchors + sorted(tags, key=lambda s: s.node_id)

    def warnings(self) -> list[str]:
        ignored = (
            ["tdoa.max_anchors is not used by the tagfilter engine (every anchor heard is)"]
            if self.config.tdoa.max_anchors
            else []
        )
        if self._local is not None:
            return ignored + list(self._local.handle("warnings", None))
        assert self._pool is not None
        answers = self._pool.ask({w: ("warnings", None) for w in range(len(self._pool))})
        return ignored + list(dict.fromkeys(w for a in answers.values() for w in a))

    def round(self, records: Iterable[Record]) -> FleetRound:
        records = list(records)
        for rec in records:
            if isinstance(rec, Anchor):
                self._anchors.setdefault(rec.id, np.asarray(rec.xyz, dtype=float))
        if self._local is not None:
            return self._local.round(records)
        assert self._pool is not None
        n = len(self._pool)
        parts: list[list[Record]] = [[] for _ in range(n)]
        for rec in records:
            if isinstance(rec, Anchor):
                for part in parts:
                    part.append(rec)
            elif type(rec) in TAG_RECORDS:
                parts[zlib.crc32(tag_of(rec).encode()) % n].append(rec)
            else:
                parts[0].append(rec)  # counted unused there
        answers = self._pool.ask({w: ("round", part) for w, part in enumerate(parts) if part})
        merged = FleetRound([])
        for answer in answers.values():
            merged.estimates += answer.estimates
            merged.update_s += answer.update_s
        return merged

    def counts(self) -> dict[str, int]:
        if self._local is not None:
            return self._local.counts()
        assert self._pool is not None
        total: dict[str, int] = defaultdict(int)
        for answer in self._pool.ask(
            {w: ("counts", None) for w in range(len(self._pool))}
        ).values():
            for k, v in answer.items():
                total[k] += v
        return dict(total)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()


def tag_of(rec: Record) -> str:
    """The tag a record is of: a TDoA's or exchange's `tag`, an altitude's `id`."""
    return str(getattr(rec, "tag", None) or getattr(rec, "id", ""))
