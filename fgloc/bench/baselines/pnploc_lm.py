"""The paper's tag solver (PnPLoc §II-B, §II-E): every epoch, a Levenberg-Marquardt fit of the
TDoAs the tag collected in it, from its last solution, each tag on its own.

An epoch is `epoch_s` of the tag's TDoAs (a round of the anchors' schedule); it is solved
when it holds TDoAs from at least three anchor pairs and is closed by the first TDoA after
it. The tag's height is its known holding height (its `altitude` records), as the paper's
2-D solutions are. With anchor selection, TDoAs heard below `min_rx_dbm` are dropped, the
subset of at most `max_anchors` anchors with the best GDOP at the last solution is used, and
a solution whose GDOP is worse than `max_gdop` is not reported. Each estimate carries the
fit's covariance (σ² (JᵀJ)⁻¹), the anchors used and their GDOP.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from fgloc.core.records import Altitude, Anchor, Estimate, Record, Tdoa, TwrOverheard, mat3, vec3
from fgloc.systems.pnploc.gdop import best_anchor_subset, gdop
from fgloc.systems.pnploc.overheard import tdoa_from_overheard

DEFAULT_SIGMA_M = 0.15
HEIGHT_SIGMA_M = 0.2  # the holding height is known to about this


@dataclass(frozen=True)
class EpochLmConfig:
    epoch_s: float = 0.2
    min_rx_dbm: float | None = None
    max_anchors: int | None = None
    max_gdop: float | None = None
    min_pairs: int = 3


@dataclass
class _Tag:
    start_s: float
    tdoas: list[Tdoa] = field(default_factory=list)
    world_p: np.ndarray | None = None
    z_m: float | None = None


class EpochLm:
    """Per-epoch LM for every tag in a stream of records; `update` returns the estimates
    of the epochs its records closed."""

    def __init__(self, config: EpochLmConfig) -> None:
        self.config = config
        self.anchors: dict[str, np.ndarray] = {}
        self.tags: dict[str, _Tag] = {}
        self.rejected = 0  # epochs not solved or not reported

    def update(self, records: Iterable[Record]) -> list[Estimate]:
        out: list[Estimate] = []
        for rec in records:
            if isinstance(rec, Anchor):
                self.anchors[rec.id] = np.asarray(rec.xyz, dtype=float)
            elif isinstance(rec, Altitude):
                if rec.id in self.tags:
                    self.tags[rec.id].z_m = rec.z
                else:
                    self.tags[rec.id] = _Tag(rec.t, z_m=rec.z)
            elif isinstance(rec, TwrOverheard):
                converted = tdoa_from_overheard(rec, self.anchors)
                if isinstance(converted, Tdoa):
                    out += self._tdoa(converted)
            elif isinstance(rec, Tdoa):
                out += self._tdoa(rec)
        return out

    def finish(self) -> list[Estimate]:
        out = [self._solve(tag_id, tag) for tag_id, tag in self.tags.items()]
        return [e for e in out if e is not None]

    def _tdoa(self, rec: Tdoa) -> list[Estimate]:
        if rec.a not in self.anchors or rec.b not in self.anchors:
            return []
        cfg = self.config
        if cfg.min_rx_dbm is not None and rec.rx_dbm is not None and rec.rx_dbm < cfg.min_rx_dbm:
            return []
        tag = self.tags.setdefault(rec.tag, _Tag(rec.t))
        out = []
        if rec.t >= tag.start_s + cfg.epoch_s:
            est = self._solve(rec.tag, tag)
            if est is not None:
                out.append(est)
            tag.start_s, tag.tdoas = rec.t, []
        tag.tdoas.append(rec)
        return out

    def _solve(self, tag_id: str, tag: _Tag) -> Estimate | None:
        rows = self._selected(tag)
        if len({(r.a, r.b) for r in rows}) < self.config.min_pairs:
            self.rejected += 1
            return None
        world_a = np.array([self.anchors[r.a] for r in rows])
        world_b = np.array([self.anchors[r.b] for r in rows])
        sigma = np.array([r.sigma or DEFAULT_SIGMA_M for r in rows])
        tdoa = np.array([r.tdoa for r in rows])
        z = tag.z_m if tag.z_m is not None else float(np.mean(world_a[:, 2]))
        start = tag.world_p[:2] if tag.world_p is not None else _centroid(world_a, world_b)

        def weighted(xy: np.ndarray) -> np.ndarray:
            p = np.array([xy[0], xy[1], z])
            model = np.linalg.norm(world_b - p, axis=1) - np.linalg.norm(world_a - p, axis=1)
            return np.asarray((model - tdoa) / sigma)

        fit = least_squares(weighted, start, method="lm")
        world_p = np.array([fit.x[0], fit.x[1], z])
        value = gdop(world_p, world_a, world_b, height_known=True)
        if not np.isfinite(value) or (
            self.config.max_gdop is not None and value > self.config.max_gdop
        ):
            self.rejected += 1
            return None
        tag.world_p = world_p
        cov = np.diag([0.0, 0.0, HEIGHT_SIGMA_M**2])
        cov[:2, :2] = np.linalg.pinv(fit.jac.T @ fit.jac)
        t = float(np.mean([r.t for r in rows]))
        used = sorted({n for r in rows for n in (r.a, r.b)})
        return Estimate(t, tag_id, vec3(world_p), mat3(cov), extra={"anchors": used, "gdop": value})

    def _selected(self, tag: _Tag) -> list[Tdoa]:
        rows = tag.tdoas
        cfg = self.config
        if cfg.max_anchors is None or not rows:
            return rows
        here = tag.world_p
        if here is None:
            world_a = np.array([self.anchors[r.a] for r in rows])
            world_b = np.array([self.anchors[r.b] for r in rows])
            z = tag.z_m if tag.z_m is not None else float(np.mean(world_a[:, 2]))
            here = np.array([*_centroid(world_a, world_b), z])
        pairs = sorted({(r.a, r.b) for r in rows})
        choice = best_anchor_subset(here, self.anchors, pairs, cfg.max_anchors, height_known=True)
        chosen = set(choice.anchors)
        return [r for r in rows if r.a in chosen and r.b in chosen]


def _centroid(world_a: np.ndarray, world_b: np.ndarray) -> np.ndarray:
    return np.asarray(np.vstack([world_a, world_b])[:, :2].mean(axis=0))
