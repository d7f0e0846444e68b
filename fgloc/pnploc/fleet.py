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

from fgloc.config import EstimatorConfig
from fgloc.estimator.graphpool import WorkerPipes
from fgloc.measurements import Anchor, Estimate, Record
from fgloc.pnploc.tag import TagFilter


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

    def handle(self, kind: str, payload: Any) -> Any:
        if kind == "counts":
            return self.counts()
        return self.round(payload)

    def round(self, records: Iterable[Record]) -> FleetRound:
        per_tag: dict[str, list[Record]] = defaultdict(list)
        for rec in records:
            if isinstance(rec, Anchor):
                self.anchors.append(rec)
                for tag in self.tags.values():
                    tag.update([rec])
            else:
                per_tag[_tag_of(rec)].append(rec)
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

    def counts(self) -> dict[str, int]:
        total: dict[str, int] = defaultdict(int)
        for tag in self.tags.values():
            for k, v in tag.counts.items():
                total[k] += v
        return dict(total)


class TagFleet:
    def __init__(self, config: EstimatorConfig, workers: int = 1) -> None:
        self._local = TagWorker(config) if workers == 1 else None
        self._pool = WorkerPipes(TagWorker, [(config,)] * workers) if workers > 1 else None

    def update(self, records: Iterable[Record]) -> FleetRound:
        if self._local is not None:
            return self._local.round(records)
        assert self._pool is not None
        n = len(self._pool)
        parts: list[list[Record]] = [[] for _ in range(n)]
        for rec in records:
            if isinstance(rec, Anchor):
                for part in parts:
                    part.append(rec)
            else:
                parts[zlib.crc32(_tag_of(rec).encode()) % n].append(rec)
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


def _tag_of(rec: Record) -> str:
    return str(getattr(rec, "tag", None) or getattr(rec, "id", ""))
