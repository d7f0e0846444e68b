"""Anchors that survey themselves (issue 26 item 6): every anchor's position, with its
covariance, from the ranges anchors measure between each other, given a few known points or
a declared local frame.

The ranges of one pair of anchors are summarised by their line-of-sight level, its spread
and how many ranges it is worth (`fgloc.estimator.pairranges`: a bounded sample per pair,
memory does not grow with the log). A start comes from classical multidimensional scaling of
the pairs' levels (a pair not measured: its shortest path through measured ones), placed on
the known points by the best rigid motion; then Levenberg-Marquardt with one factor per pair,
`|p_a - p_b| + b` (`factors.biased_range`, `b` the ranges' common bias), re-weighed at each
solution:

- each pair's sigma is `hypot(s, spread / sqrt(count))`, where `s`, the pairs' common
  systematic error (antenna delays, a wall's excess), is *estimated* from the solution's
  residuals (their median absolute deviation, corrected for the unknowns fitted), not
  declared;
- a pair whose median is longer than the solution is weighed down faster (a Huber kernel at
  `long_k` sigmas) than one that is shorter (`short_k`): NLOS excess only lengthens ranges;
- every anchor that is not known carries a weak prior (`free_sigma_m`) at its start, so an
  anchor the ranges do not fix shows as a large sigma, never a failed solve.

Three known points fix the frame only up to the reflection through their plane (any three
points lie in one plane): both reflections are solved, and the ranges decide between them
when their costs at one common scale differ by more than `decide_chi2`, or when both
converge to one solution; otherwise the one whose anchors stand closest to the known
points' heights is kept and the survey says it was not decided. The
declared frame (`frame=(o, x, p)`: `o` at the origin, `x` on the +x axis, `p` in the xy plane
at +y) has the same mirror, through z = 0: +z is then the side of the anchor farthest from
that plane, and the survey says so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

from factors.biased_range import biased_range_factor
from factors.noise import huber_cost, huber_weights
from fgloc.core.errors import ConfigError
from fgloc.estimator.pairranges import MAD_TO_SIGMA, PairRange


@dataclass(frozen=True)
class SurveyConfig:
    long_k: float = 0.75  # Huber width (sigmas) for a pair longer than the solution (NLOS)
    short_k: float = 1.5  # ... and shorter
    free_sigma_m: float = 100.0  # the weak prior on an anchor that is not known
    exact_sigma_m: float = 1e-3  # a known point given without a sigma
    min_scale_m: float = 1e-3  # the systematic error is never taken below this
    start_scale_m: float = 0.05  # ... nor, before the first solution, other than this
    reweighs: int = 8  # solutions between re-weighings, at most
    decide_chi2: float = 9.0  # the reflections' cost difference the ranges decide by
    determined_sigma_m: float = 1.0  # an anchor with a larger sigma is undetermined
    estimate_bias: bool = True  # one range bias common to every pair, estimated
    bias_prior_sigma_m: float = 0.3  # antenna delays are tens of centimetres at most
    height_sigma_m: float = 0.05  # a height given for an anchor (`heights`)
    pair_levels: Literal["mixture", "median"] = "mixture"  # a pair's range: LOS level or median
    max_anchors: int = 1000  # the most a survey solves (its time grows fast beyond hundreds)
    same_solution_m: float = 0.01  # two reflections' solutions this close are one
    flat_is_undetermined: bool = True  # a flat layout's heights, without `heights`, are not


@dataclass(frozen=True)
class KnownPoint:
    xyz: tuple[float, float, float]
    sigma_m: float | None = None


@dataclass(frozen=True)
class SurveyedAnchor:
    id: str
    xyz: np.ndarray
    cov: np.ndarray  # 3 x 3, m^2
    known: bool
    links: int  # pairs measured with it
    determined: bool

    @property
    def sigma_m(self) -> float:
        """The largest standard deviation of any direction (m)."""
        return float(np.sqrt(max(np.linalg.eigvalsh(self.cov).max(), 0.0)))


@dataclass(frozen=True)
class Survey:
    anchors: dict[str, SurveyedAnchor]
    scale_m: float  # the pairs' systematic error, estimated
    pairs_used: int
    down_weighted: list[tuple[str, str, float]]  # pairs weighed below 0.5: (a, b, residual m)
    bias_m: float  # the ranges' common bias, estimated (0 when not)
    bias_sigma_m: float
    reflection: str  # how the mirror of the frame was decided
    decided: bool
    other_cost_delta: float  # chi-square of the reflection not kept, minus the one kept
    unreached: list[str]  # anchors in no measured component with the frame
    flat_sigma_m: float  # the out-of-plane sigma ranges alone leave a flat layout (0: none)
    known_misfit: list[tuple[str, str, float]]  # pairs of known anchors: level - bias - distance


def _key(i: int) -> int:
    return int(gtsam.symbol("s", i))


BIAS_KEY = int(gtsam.symbol("c", 0))


def classical_mds(dist: np.ndarray, dim: int = 3) -> np.ndarray:
    """Points whose distances best match the full matrix `dist` (n x n), centred."""
    n = len(dist)
    j = np.eye(n) - np.ones((n, n)) / n
    b = -0.5 * j @ (dist**2) @ j
    w, v = np.linalg.eigh(b)
    order = np.argsort(w)[::-1][:dim]
    return v[:, order] * np.sqrt(np.maximum(w[order], 0.0))


def rigid_fit(src: np.ndarray, dst: np.ndarray, proper: bool) -> tuple[np.ndarray, np.ndarray]:
    """R, t with R src + t ~ dst (least squares); R a rotation (`proper`) or a reflection."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.eye(3)
    want = 1.0 if proper else -1.0
    if np.sign(np.linalg.det(vt.T @ u.T)) != want:
        d[2, 2] = -1.0
    r = vt.T @ d @ u.T
    return r, cd - r @ cs


def survey_anchors(
    pairs: Sequence[PairRange],
    known: Mapping[str, KnownPoint],
    frame: tuple[str, str, str] | None = None,
    config: SurveyConfig | None = None,
    heights: Mapping[str, float] | None = None,
) -> Survey:
    """Every anchor's position and covariance from the pairs' ranges; the frame from `known`
    (at least three points not on a line) or the declared `frame`; `heights`: anchors whose
    height alone is known (to `height_sigma_m`). A `ConfigError` says what is missing."""
    cfg = config or SurveyConfig()
    heights = dict(heights or {})
    ids = sorted({n for p in pairs for n in (p.a, p.b)} | set(known))
    index = {n: i for i, n in enumerate(ids)}
    if frame is not None and (len(set(frame)) != 3 or any(n not in index for n in frame)):
        raise ConfigError(f"frame {frame}: three different anchors that range others")
    if frame is not None and (known or heights):
        raise ConfigError(
            "a declared frame takes no known points and no heights (its z = 0 "
            "is the plane through its three anchors, not the log's)"
        )
    if frame is None and len(known) < 3:
        raise ConfigError(
            f"{len(known)} known anchors: a survey needs three (not on a line) or a frame"
        )
    gauge = list(frame) if frame is not None else sorted(known)
    n = len(ids)
    rows = [index[p.a] for p in pairs] + [index[p.b] for p in pairs]
    cols = [index[p.b] for p in pairs] + [index[p.a] for p in pairs]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    _, label = connected_components(graph, directed=False)
    home = label[index[gauge[0]]]
    apart = [g for g in gauge if label[index[g]] != home]
    if apart:
        raise ConfigError(
            f"{', '.join(apart)}: no ranges link it to {gauge[0]}, so it cannot hold the frame"
        )
    placed = [m for m in ids if label[index[m]] == home]
    if len(placed) > cfg.max_anchors:
        raise ConfigError(
            f"{len(placed)} anchors in one survey: at most {cfg.max_anchors} "
            "(survey a part of the site at a time)"
        )
    unreached = [m for m in ids if label[index[m]] != home]
    sub = {m: i for i, m in enumerate(placed)}
    used = [p for p in pairs if p.a in sub and p.b in sub]
    problem = _Problem(
        placed, sub, used, known, frame, {m: h for m, h in heights.items() if m in sub}, cfg
    )
    dist = np.zeros((len(placed), len(placed)))
    for p in used:
        dist[sub[p.a], sub[p.b]] = dist[sub[p.b], sub[p.a]] = max(p.range_m, 1e-6)
    start = classical_mds(shortest_path(dist, directed=False))
    try:
        solved = [problem.solve(x0) for x0 in _starts(start, sub, known, frame)]
        best, how, decided, delta = _choose(solved, problem)
        return problem.result(best, how, decided, delta, unreached)
    except RuntimeError as err:  # GTSAM: an indeterminate system
        raise ConfigError(
            "the anchors' ranges leave the survey's system singular (anchors at one point, "
            f"or the frame's anchors nearly on a line?): {str(err).splitlines()[0]}"
        ) from err


def _choose(solved: list[_Solved], problem: _Problem) -> tuple[_Solved, str, bool, float]:
    """The reflection kept, how it was decided, whether the ranges (or heights) did, and the
    other's cost minus the kept one's at one common scale."""
    if problem.frame is not None:
        return (
            solved[0],
            "declared frame: +z towards the anchor farthest from its plane",
            False,
            0.0,
        )
    scale = min(s.scale for s in solved)
    costs = [problem.cost(s, scale) for s in solved]
    order = sorted(range(len(solved)), key=lambda k: costs[k])
    best = solved[order[0]]
    if len(solved) < 2:
        return best, "by the ranges", True, float("inf")
    other = solved[order[1]]
    delta = costs[order[1]] - costs[order[0]]
    apart = max(
        float(np.linalg.norm(best.values.atPoint3(_key(i)) - other.values.atPoint3(_key(i))))
        for i in range(len(problem.placed))
    )
    if problem.heights:
        return best, "by the anchors' heights", True, delta
    if apart < problem.cfg.same_solution_m:
        return best, "by the ranges: both reflections converge to one solution", True, delta
    if delta > problem.cfg.decide_chi2:
        return best, "by the ranges", True, delta
    keep = min(solved, key=lambda s: _height_spread(s.values, problem.placed, problem.known))
    return keep, "not by the ranges: nearest the known heights", False, delta


def _starts(
    start: np.ndarray,
    sub: dict[str, int],
    known: Mapping[str, KnownPoint],
    frame: tuple[str, str, str] | None,
) -> list[np.ndarray]:
    """The start placed in the frame, once per reflection."""
    if frame is not None:
        o, x, p = (start[sub[m]] for m in frame)
        ex = (x - o) / max(float(np.linalg.norm(x - o)), 1e-9)
        ey = (p - o) - ex * float(ex @ (p - o))
        if np.linalg.norm(ey) < 1e-2 * max(float(np.linalg.norm(p - o)), 1e-9):
            raise ConfigError(f"frame {frame}: its three anchors are (nearly) on a line")
        ey /= np.linalg.norm(ey)
        local = (start - o) @ np.stack([ex, ey, np.cross(ex, ey)]).T
        far = int(np.argmax(np.abs(local[:, 2])))
        if local[far, 2] < 0:
            local[:, 2] *= -1.0
        return [local]
    names = [m for m in sorted(known) if m in sub]
    if len(names) < 3:
        raise ConfigError("fewer than three known anchors range the others")
    dst = np.array([known[m].xyz for m in names], dtype=float)
    sv = np.linalg.svd(dst - dst.mean(0), compute_uv=False)
    if sv[1] < 1e-2 * max(sv[0], 1e-9):
        raise ConfigError(f"the known anchors ({', '.join(names)}) are (nearly) on a line")
    src = start[[sub[m] for m in names]]
    out = []
    for proper in (True, False):
        r, t = rigid_fit(src, dst, proper)
        out.append(start @ r.T + t)
    return out


def _height_spread(
    values: gtsam.Values, placed: list[str], known: Mapping[str, KnownPoint]
) -> float:
    """How far the unknown anchors stand outside the known ones' span of heights (m)."""
    zk = np.array([known[m].xyz[2] for m in known if m in placed])
    z = np.array([values.atPoint3(_key(i))[2] for i, m in enumerate(placed) if m not in known])
    return float(np.sum(np.maximum(zk.min() - z, 0.0) + np.maximum(z - zk.max(), 0.0)))


@dataclass
class _Solved:
    values: gtsam.Values
    cost: float  # robust chi-square of the ranges at the estimated scale
    scale: float
    weights: np.ndarray
    graph: gtsam.NonlinearFactorGraph


@dataclass
class _Problem:
    placed: list[str]
    sub: dict[str, int]
    used: list[PairRange]
    known: Mapping[str, KnownPoint]
    frame: tuple[str, str, str] | None
    heights: dict[str, float]
    cfg: SurveyConfig

    def graph(self, x0: np.ndarray, sigmas: np.ndarray) -> gtsam.NonlinearFactorGraph:
        cfg, sub, g = self.cfg, self.sub, gtsam.NonlinearFactorGraph()
        for p, s in zip(self.used, sigmas, strict=True):
            noise = gtsam.noiseModel.Isotropic.Sigma(1, float(s))
            ka, kb = _key(sub[p.a]), _key(sub[p.b])
            if cfg.estimate_bias:
                g.add(biased_range_factor(ka, kb, BIAS_KEY, p.range_m, noise))
            else:
                g.add(gtsam.RangeFactor3(ka, kb, p.range_m, noise))
        if cfg.estimate_bias:
            g.add(
                gtsam.PriorFactorDouble(
                    BIAS_KEY, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, cfg.bias_prior_sigma_m)
                )
            )
        e, f = cfg.exact_sigma_m, cfg.free_sigma_m
        for m, i in sub.items():
            if self.frame is None and m in self.known:
                sigma = self.known[m].sigma_m or e
                g.add(
                    gtsam.PriorFactorPoint3(
                        _key(i),
                        np.asarray(self.known[m].xyz, float),
                        gtsam.noiseModel.Isotropic.Sigma(3, sigma),
                    )
                )
                continue
            g.add(gtsam.PriorFactorPoint3(_key(i), x0[i], gtsam.noiseModel.Isotropic.Sigma(3, f)))
            if m in self.heights:
                target = np.array([x0[i][0], x0[i][1], self.heights[m]])
                height = gtsam.noiseModel.Diagonal.Sigmas(np.array([f, f, cfg.height_sigma_m]))
                g.add(gtsam.PriorFactorPoint3(_key(i), target, height))
        if self.frame is not None:  # o at the origin, x on +x (y = z = 0), p at z = 0
            for m, sig in zip(self.frame, ((e, e, e), (f, e, e), (f, f, e)), strict=True):
                target = np.where(np.array(sig) == f, x0[sub[m]], 0.0)
                axes = gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))
                g.add(gtsam.PriorFactorPoint3(_key(sub[m]), target, axes))
        return g

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """Each pair's median minus its distance and the bias (positive: measured longer)."""
        bias = values.atDouble(BIAS_KEY) if self.cfg.estimate_bias else 0.0
        at = {m: values.atPoint3(_key(i)) for m, i in self.sub.items()}
        return np.array(
            [p.range_m - bias - float(np.linalg.norm(at[p.a] - at[p.b])) for p in self.used]
        )

    def solve(self, x0: np.ndarray) -> _Solved:
        """LM from `x0`, the pairs re-weighed at each solution until the weights settle."""
        cfg = self.cfg
        values = gtsam.Values()
        for i in range(len(self.placed)):
            values.insert(_key(i), x0[i])
        if cfg.estimate_bias:
            values.insert(BIAS_KEY, 0.0)
        fixed = 6 if self.frame is not None else 3 * sum(m in self.sub for m in self.known)
        unknowns = 3 * len(self.placed) - fixed + int(cfg.estimate_bias) - len(self.heights)
        redundancy = max(len(self.used) - max(unknowns, 0), 1)
        scale, weights = cfg.start_scale_m, np.ones(len(self.used))
        spread2 = self.spread2()
        for _ in range(cfg.reweighs):
            graph = self.graph(x0, np.sqrt(scale**2 + spread2) / np.sqrt(weights))
            values = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
            r = self.residuals(values)
            mad = MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r))))
            # a fit's residuals are smaller than the errors by the unknowns it took
            scale = max(mad * float(np.sqrt(len(self.used) / redundancy)), cfg.min_scale_m)
            new = huber_weights(*self._widths(r / np.sqrt(scale**2 + spread2)))
            settled = bool(np.allclose(new, weights, atol=1e-3))
            weights = new
            if settled:
                break
        graph = self.graph(x0, np.sqrt(scale**2 + spread2) / np.sqrt(weights))
        values = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
        solved = _Solved(values, 0.0, scale, weights, graph)
        solved.cost = self.cost(solved, scale)
        return solved

    def cost(self, s: _Solved, scale: float) -> float:
        """The robust chi-square of a solution's ranges at `scale`."""
        z = self.residuals(s.values) / np.sqrt(scale**2 + self.spread2())
        return float(np.sum(2.0 * huber_cost(*self._widths(z))))

    def spread2(self) -> np.ndarray:
        """Each pair's level's variance from its own samples."""
        return np.array([p.spread_m**2 / max(p.count, 1) for p in self.used])

    def _widths(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residuals and each one's kernel width: narrower for a longer pair."""
        return z, np.where(z > 0, self.cfg.long_k, self.cfg.short_k)

    def result(
        self, s: _Solved, how: str, decided: bool, delta: float, unreached: list[str]
    ) -> Survey:
        cfg, values = self.cfg, s.values
        marginals = gtsam.Marginals(s.graph, values)
        links = dict.fromkeys(self.placed, 0)
        for p in self.used:
            links[p.a] += 1
            links[p.b] += 1
        at = np.array([values.atPoint3(_key(i)) for i in range(len(self.placed))])
        flat, normal = self._flatness(at, s.scale)
        anchors = {}
        for m, i in self.sub.items():
            cov = np.asarray(marginals.marginalCovariance(_key(i)), dtype=float)
            free = m not in self.heights and not (self.frame is None and m in self.known)
            flat_here = flat > 0 and free and (self.frame is None or m not in self.frame[:1])
            if flat_here:
                along = float(normal @ cov @ normal)
                cov = cov + max(flat**2 - along, 0.0) * np.outer(normal, normal)
            sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))
            # a flat layout's heights are not the ranges' to give: the widened sigma is a
            # lower bound (the errors reached three times it), so they are not determined
            determined = sigma <= cfg.determined_sigma_m and not (
                flat_here and cfg.flat_is_undetermined
            )
            known = m in self.known and self.frame is None
            anchors[m] = SurveyedAnchor(m, at[i].copy(), cov, known, links[m], determined)
        r = self.residuals(values)
        low = [
            (p.a, p.b, float(e)) for p, w, e in zip(self.used, s.weights, r, strict=True) if w < 0.5
        ]
        bias = bias_sigma = 0.0
        if cfg.estimate_bias:
            bias = float(values.atDouble(BIAS_KEY))
            bias_sigma = float(np.sqrt(marginals.marginalCovariance(BIAS_KEY)[0, 0]))
        given = {m: np.asarray(k.xyz, dtype=float) for m, k in self.known.items()}
        misfit = [
            (p.a, p.b, p.range_m - bias - float(np.linalg.norm(given[p.a] - given[p.b])))
            for p in self.used
            if self.frame is None and p.a in given and p.b in given
        ]
        return Survey(
            anchors,
            s.scale,
            len(self.used),
            low,
            bias,
            bias_sigma,
            how,
            decided,
            delta,
            unreached,
            flat,
            sorted(misfit, key=lambda x: -abs(x[2])),
        )

    def _flatness(self, at: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
        """A layout that is nearly flat moves an anchor out of its plane by `d` at a cost of
        about d^2 / (2 L) in range (L a typical pair's length), which the ranges cannot tell
        from their error `scale` when d < sqrt(2 L scale): that d (0 if the layout is not
        that flat, or heights are given) and the plane's normal."""
        centred = at - at.mean(0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        normal = vt[-1]
        if self.heights or len(at) < 4:
            return 0.0, normal
        length = float(np.median([p.range_m for p in self.used]))
        d = float(np.sqrt(2.0 * length * scale))
        out_of_plane = float(sv[-1] / np.sqrt(len(at)))
        return (d if out_of_plane < d else 0.0), normal
