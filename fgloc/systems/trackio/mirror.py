"""The mirror ambiguity at entry: two hypotheses of a node, and the evidence between them.

Ranges from other ends on a straight line (a UAV flying STRAIGHT past the building) fit a
node and its mirror image through the vertical plane of that line equally well: no range
separates them. A node entering from an aperture therefore has candidate fits: the best fit,
a fit started from its reflection through the other ends' principal line, and the solver's
runner-up. They are judged, in this order, by

1. the ranges alone: a candidate failing the chi-square test (`LvSolution.inconsistency`)
   and worse than the best by a likelihood ratio beyond Wald's bound (below) is out;
2. the regions (`fgloc.systems.trackio.region`): a candidate that fails the chi-square test or whose
   probability of lying where the regions allow is under `REGION_ALPHA` is out. If no
   candidate in the regions passes the chi-square test, the region contradicts the ranges:
   that is reported and the regions are set aside for this node (the range evidence
   decides, as without a region);
3. a sequential probability ratio test (Wald) between the two best left, on the
   log-likelihood ratio of the ranges: disjoint blocks of an aperture's length, each
   scored under both hypotheses' fits of that block (the fits' own Gaussian model), are
   summed. A block counts only where its other ends leave their line by more than their
   own position error explains (`off_line_sigmas2`): a UAV flying straight, whose
   estimated track wobbles by its own error, gives no evidence, however many ranges (an
   error shared by all of them is one draw, not one per range). The test decides at
   |ln LR| >= ln((1 - beta) / alpha), alpha = beta = 1 % (Wald's bound, 4.6): as the
   UAV's path bends the evidence grows and one side wins; on a straight line both
   hypotheses are kept and the node waits, saying so.

What won, how and when is reported per node (`MirrorDecision.report`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from fgloc.core.records import Region
from fgloc.estimator.initialize import DISTINCT_M, OUTLIER_SIGMAS, Aperture, LvSolution
from fgloc.estimator.policy import EntryChoice, Refit
from fgloc.systems.trackio.region import REGION_ALPHA, RegionPrism, p_allowed

SPRT_ALPHA = 0.01  # P(decide for the mirror | the node is on the other side)
SPRT_BETA = 0.01
WALD_BOUND = float(np.log((1.0 - SPRT_BETA) / SPRT_ALPHA))  # 4.6 nats
GEOMETRY_CHI2 = float(chi2.ppf(0.95, 1))  # other ends off their line beyond their own 95 %
MIN_END_SIGMA_M = 1e-3  # an exact end (an anchor) is still known only this well


@dataclass
class _Track:
    """The sequential test of one pending node: its reference line (fixed when it first had
    two hypotheses, so sides keep their names), the banked log-likelihood ratio of the
    closed blocks, ln L(side +) / L(side -), and where the next block starts."""

    world_c0: np.ndarray
    world_n: np.ndarray
    t_first: float
    banked_llr: float = 0.0
    bank_until_t: float = -np.inf
    blocks: int = 0


# which fit a node enters with, what hypotheses there were, what decided and when
MirrorDecision = EntryChoice


@dataclass
class MirrorResolver:
    """Regions of the log and the per-node sequential tests."""

    regions: list[RegionPrism] = field(default_factory=list)
    tracks: dict[str, _Track] = field(default_factory=dict)

    def add_region(self, record: Region) -> None:
        self.regions.append(RegionPrism.of(record, len(self.regions)))

    def forget(self, node_id: str) -> None:
        self.tracks.pop(node_id, None)

    def resolve(
        self,
        node_id: str,
        sol: LvSolution,
        ap: Aperture,
        end_sigma_m: np.ndarray,
        refit: Refit,
        now: float,
    ) -> MirrorDecision:
        """Which fit a pending node enters with, if any (see the module docstring)."""
        candidates = [sol, *alternatives(sol, ap, refit)]
        if off_line_sigmas2(ap, end_sigma_m, np.ones(len(ap), bool)) <= GEOMETRY_CHI2:
            candidates = symmetric(candidates, *principal_line(ap.world_c))
        regions = [r for r in self.regions if r.applies(node_id)]
        p_region = [p_allowed(regions, node_id, c.world_p, c.cov) for c in candidates]
        fits = [c.inconsistency() is None for c in candidates]
        if len(candidates) == 1 and (not regions or p_region[0] >= REGION_ALPHA):
            self.forget(node_id)
            return MirrorDecision(sol)
        least = min(c.cost for c in candidates)
        # the ranges rule a candidate out when it fails their chi-square test and is worse than
        # the best by a decisive likelihood ratio: failing the test alone, as the best nearly
        # does too, is no evidence between them
        pool = [i for i, c in enumerate(candidates) if fits[i] or c.cost - least < WALD_BOUND]
        in_region = [i for i in pool if fits[i] and p_region[i] >= REGION_ALPHA]
        contradiction = None
        if regions and not in_region and any(fits[i] for i in pool):
            contradiction = ", ".join(r.name for r in regions)
        by_region = bool(regions) and bool(in_region) and len(in_region) < len(pool)
        if regions and in_region:
            pool = in_region
        report = _report(candidates, p_region, fits, regions, now, contradiction)
        if not any(fits[i] for i in pool):  # nothing fits: the entry tests say so
            return MirrorDecision(sol, report=report, contradiction=contradiction)
        if len(pool) == 1:
            how = _single_reason(len(candidates), by_region)
            chosen = candidates[pool[0]]
            rejected = [_xyz(c.world_p) for c in candidates if c is not chosen]
            how |= {
                "chosen": _xyz(chosen.world_p),
                "rejected": rejected,
                "t_decided": round(now, 3),
            }
            self.forget(node_id)
            return MirrorDecision(
                _decided(chosen), report=report | how, contradiction=contradiction
            )
        best, other = sorted(pool, key=lambda i: candidates[i].cost)[:2]
        return self._sequential(
            node_id,
            candidates[best],
            candidates[other],
            ap,
            end_sigma_m,
            now,
            report,
            contradiction,
        )

    def _sequential(
        self,
        node_id: str,
        a: LvSolution,
        b: LvSolution,
        ap: Aperture,
        end_sigma_m: np.ndarray,
        now: float,
        report: dict[str, object],
        contradiction: str | None,
    ) -> MirrorDecision:
        track = self.tracks.get(node_id)
        if track is None:
            c0, n = principal_line(ap.world_c)
            track = self.tracks[node_id] = _Track(c0, n, now)
        plus, minus = (a, b) if self._side(track, a) >= self._side(track, b) else (b, a)
        new = ap.t_s > track.bank_until_t
        spread = off_line_sigmas2(ap, end_sigma_m, new)
        block = window_llr(plus, minus, ap, new) if spread > GEOMETRY_CHI2 else 0.0
        llr = track.banked_llr + block
        if bool(np.all(new)):  # a whole aperture of ranges not yet banked: close the block
            track.banked_llr, track.bank_until_t = llr, float(ap.t_s.max())
            track.blocks += 1
        report = report | {
            "llr": round(llr, 2),
            "wald_bound": round(WALD_BOUND, 2),
            "t_first": round(track.t_first, 3),
            "blocks": track.blocks,
            "off_line_chi2": round(spread, 2),
        }
        if abs(llr) < WALD_BOUND:
            reason = (
                "not localisable yet: ambiguous, two mirror hypotheses kept "
                f"({_fmt(plus.world_p)} and {_fmt(minus.world_p)}; ln LR {llr:+.1f}, "
                f"decides at +-{WALD_BOUND:.1f}): {self._remedy(node_id, contradiction, spread)}"
            )
            return MirrorDecision(None, reason, report, contradiction)
        winner, loser = (plus, minus) if llr > 0 else (minus, plus)
        self.forget(node_id)
        how = {
            "decided_by": "ranges: sequential test",
            "chosen": _xyz(winner.world_p),
            "rejected": [_xyz(loser.world_p)],
            "t_decided": round(now, 3),
        }
        return MirrorDecision(_decided(winner), report=report | how, contradiction=contradiction)

    def _remedy(self, node_id: str, contradiction: str | None, spread: float) -> str:
        """What would let a waiting node enter: a region that allows one side only, or a
        flight path that leaves its line (evidence counts from `GEOMETRY_CHI2` up)."""
        if spread > GEOMETRY_CHI2:
            return (
                f"the flight path bends here (off_line_chi2 {spread:.2f} > {GEOMETRY_CHI2:.2f}): "
                "each aperture of it adds evidence, more flight decides"
            )
        names = ", ".join(f"'{r.name}'" for r in self.regions if r.applies(node_id))
        if contradiction is not None:
            region = f"the region {names} contradicts the ranges (check its polygon); a "
        elif names:
            region = f"the region {names} allows both: a "
        else:
            region = "a "
        return (
            f"the flight path is a straight line here (off_line_chi2 {spread:.2f}, evidence "
            f"counts above {GEOMETRY_CHI2:.2f}); to resolve it, {region}`region` record in the "
            "log that allows one side only (the building's footprint, docs/mirror.md) or a "
            "flight path that turns off the line"
        )

    @staticmethod
    def _side(track: _Track, sol: LvSolution) -> float:
        return float((sol.world_p[:2] - track.world_c0) @ track.world_n)


def symmetric(
    candidates: list[LvSolution], world_c0: np.ndarray, world_n: np.ndarray
) -> list[LvSolution]:
    """For other ends on a line within their own error: each candidate, the best first, with
    its exact reflection through the line's vertical plane in place of the fit found near
    it. The ranges cannot tell them apart there (what the fits differ by is the other ends'
    own error), so a pair is judged as one, by the better fit's residuals."""
    out: list[LvSolution] = []
    for c in sorted(candidates, key=lambda c: c.cost):
        if any(np.linalg.norm(c.world_p - o.world_p) <= DISTINCT_M for o in out):
            continue
        out.append(c)
        image = reflected(c, world_c0, world_n)
        if np.linalg.norm(image.world_p - c.world_p) > DISTINCT_M:
            out.append(image)
    return out


def reflected(sol: LvSolution, world_c0: np.ndarray, world_n: np.ndarray) -> LvSolution:
    """`sol` mirrored through the vertical plane of the horizontal line (c0, normal n):
    position, velocity and covariance."""
    m = np.eye(3)
    m[:2, :2] -= 2.0 * np.outer(world_n, world_n)
    p = sol.world_p.copy()
    p[:2] -= 2.0 * float((p[:2] - world_c0) @ world_n) * world_n
    m6 = np.kron(np.eye(2), m)
    return replace(
        sol, world_p=p, world_v=m @ sol.world_v, cov=m6 @ sol.cov @ m6.T, runner_up_p=None
    )


def alternatives(sol: LvSolution, ap: Aperture, refit: Refit) -> list[LvSolution]:
    """Fits other than `sol`, at least `DISTINCT_M` from it and from each other: one started
    from the reflection of `sol` through the vertical plane of the other ends' principal
    line, one from the solver's runner-up."""
    image = reflected(sol, *principal_line(ap.world_c))
    starts = [(image.world_p, image.world_v)]
    if sol.runner_up_p is not None:
        starts.append((np.asarray(sol.runner_up_p, float), sol.world_v))
    found: list[LvSolution] = []
    for guess_p, guess_v in starts:
        fit = refit(guess_p, guess_v)
        if fit is None:
            continue
        if all(np.linalg.norm(fit.world_p - f.world_p) > DISTINCT_M for f in (sol, *found)):
            found.append(fit)
    return found


def principal_line(world_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal line the other ends lie nearest to: its centroid and its unit normal
    (the direction of least spread)."""
    xy = world_c[:, :2]
    c0 = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - c0, full_matrices=True)
    normal = vt[-1] if len(vt) > 1 else np.array([0.0, 1.0])
    return c0, normal / max(float(np.linalg.norm(normal)), 1e-12)


def off_line_sigmas2(ap: Aperture, end_sigma_m: np.ndarray, rows: np.ndarray) -> float:
    """How far the other ends of `rows` leave their own principal line, in their own position
    sigmas: the mean of (offset / sigma across the line)^2. A mean, not a sum: an end's error
    is shared by its ranges (one draw, not one per range). Below `GEOMETRY_CHI2` the layout
    is a line within what the ends' own errors explain, and the ranges carry no evidence
    between mirror images (a UAV's estimated wobble is not a bend of its path)."""
    if int(np.sum(rows)) < 3:
        return 0.0
    world_c = ap.world_c[rows]
    c0, n = principal_line(world_c)
    offset = (world_c[:, :2] - c0) @ n
    across = np.maximum(end_sigma_m[rows] / np.sqrt(2.0), MIN_END_SIGMA_M)
    return float(np.mean((offset / across) ** 2))


def window_llr(plus: LvSolution, minus: LvSolution, ap: Aperture, rows: np.ndarray) -> float:
    """ln L(plus) - ln L(minus) of the aperture's `rows` (a boolean mask), each range Gaussian
    with its aperture sigma (which holds its other end's position sigma) as the fits take
    it; a range more than `OUTLIER_SIGMAS` off under either hypothesis is left out of both."""
    r_p, r_m = _residuals(plus, ap) / ap.sigma_m, _residuals(minus, ap) / ap.sigma_m
    keep = rows & (np.abs(r_p) <= OUTLIER_SIGMAS) & (np.abs(r_m) <= OUTLIER_SIGMAS)
    return float(0.5 * np.sum(r_m[keep] ** 2 - r_p[keep] ** 2))


def _residuals(sol: LvSolution, ap: Aperture) -> np.ndarray:
    """Measured minus fitted range (m)."""
    world_p = sol.world_p + np.outer(ap.t_s - sol.t_ref, sol.world_v)
    return ap.range_m - np.linalg.norm(world_p - ap.world_c, axis=1)


def _decided(sol: LvSolution) -> LvSolution:
    return replace(sol, ambiguous=False, runner_up_p=None)


def _single_reason(n_candidates: int, by_region: bool) -> dict[str, object]:
    if by_region:
        return {"decided_by": "region"}
    if n_candidates > 1:
        return {"decided_by": "ranges: the other hypotheses fail the chi-square test"}
    return {"decided_by": "ranges"}


def _report(
    candidates: list[LvSolution],
    p_region: list[float],
    fits: list[bool],
    regions: list[RegionPrism],
    now: float,
    contradiction: str | None,
) -> dict[str, object]:
    hypotheses = [
        {"xyz": _xyz(c.world_p), "fits_ranges": ok} | ({"p_region": round(p, 4)} if regions else {})
        for c, p, ok in zip(candidates, p_region, fits, strict=True)
    ]
    out: dict[str, object] = {"hypotheses": hypotheses, "t": round(now, 3)}
    if contradiction is not None:
        out["region_contradicted"] = contradiction
    return out


def _xyz(p: np.ndarray) -> list[float]:
    return [round(float(c), 2) for c in p]


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(c):.1f}" for c in p) + ")"
