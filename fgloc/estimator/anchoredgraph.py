"""The graph of a node that ranges fixed anchors only (`anchored.py`): its ranges as arrays,
the anchors' plane, a start on either side of it, the factors, the height bounds as priors
held where they bind, and the fit of the sigmas' scales. See `anchored.py` for the model."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.ndimage import median_filter

from fgloc.core.config import EstimatorConfig
from fgloc.core.timebase import nearest_index
from fgloc.estimator.bodygraph import a_key, c_key, l_key, solve, t_key, tie_factor, x_key
from fgloc.estimator.spans import span_window
from fgloc.estimator.variance import GroupScale, group_factors, updated_scales

NOISE_GROUPS = ("motion", "range", "link_bias")
NOISE_ROUNDS = 25
NOISE_SETTLED = 0.01
START_WINDOW_S = 1.0  # the start multilaterates the ranges of each window this long
MIN_START_DZ_M = 0.5  # a start this far off the anchors' plane at least (none is on it)
MEDIAN_WINDOWS = 5  # the start's running median
MIN_STEP_S = 1e-3  # the random walk's shortest interval
ROT_SIGMA = 1e-2  # the Pose3 states' rotations: unused by ranges, held at identity
FREE_SIGMA = 1e4  # what a prior leaves open (m, rad)
BOUND_ROUNDS = 12  # active-set rounds of the height bounds
BOUND_SLACK_M = 1e-3  # a position this far past a bound takes a prior


@dataclass
class PointRows:
    """The node's ranges to anchors as arrays, in time order: each range's time, state index,
    anchor index, range and sigma; the states' times; the anchors (sorted IDs, positions)."""

    times: np.ndarray
    t: np.ndarray
    pose: np.ndarray
    anchor: np.ndarray
    r: np.ndarray
    sigma: np.ndarray
    anchors: list[str]
    anchor_xyz: np.ndarray  # (anchors, 3)

    def between(self, t0: float, t1: float) -> PointRows:
        """The ranges from `t0` to `t1` (inclusive), their states numbered from 0."""
        keep, first, last = span_window(self.t, self.pose, t0, t1)
        return PointRows(
            self.times[first:last],
            self.t[keep],
            self.pose[keep] - first,
            self.anchor[keep],
            self.r[keep],
            self.sigma[keep],
            self.anchors,
            self.anchor_xyz,
        )

    @property
    def used_anchors(self) -> list[int]:
        return sorted(set(self.anchor.tolist()))


@dataclass(frozen=True)
class Plane:
    """The anchors' best-fitting plane: a point on it, its unit normal (pointing up where it
    is not horizontal... its z non-negative) and the anchors' rms distance from it."""

    centre: np.ndarray
    normal: np.ndarray
    rms_m: float

    def side(self, p: np.ndarray) -> np.ndarray:
        """Signed distance of points (n x 3) from the plane, along the normal."""
        return (np.atleast_2d(p) - self.centre) @ self.normal

    def reflect(self, p: np.ndarray) -> np.ndarray:
        return np.atleast_2d(p) - 2.0 * self.side(p)[:, None] * self.normal


def plane_of(anchor_xyz: np.ndarray) -> Plane:
    centre = anchor_xyz.mean(axis=0)
    _, s, vt = np.linalg.svd(anchor_xyz - centre)
    normal = vt[-1] if len(s) >= 3 else np.array([0.0, 0.0, 1.0])
    if normal[2] < 0 or (normal[2] == 0 and normal @ np.ones(3) < 0):
        normal = -normal
    rms = float(np.sqrt(np.mean(((anchor_xyz - centre) @ normal) ** 2)))
    return Plane(centre, normal, rms)


# -- the start ---------------------------------------------------------------------------------


def start_points(rows: PointRows, plane: Plane, sign: float, counts: Counter[str]) -> np.ndarray:
    """Each state's start (n x 3) on the `sign` side of the anchors' plane: the ranges of
    each START_WINDOW_S multilaterated in the plane's frame, linearly (r^2 = w - 2 a.p +
    |a|^2 in the plane's coordinates u, v, with w = |p|^2 + h^2 and h the height off the
    plane, the anchors taken in it), h = sign * sqrt(w - |p|^2) and at least MIN_START_DZ_M
    (on the plane both sides are one, and LM would not leave it), a running median over
    windows, each state the nearest window's."""
    e1 = np.cross(plane.normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(plane.normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(plane.normal, e1)
    basis = np.column_stack([e1, e2])
    a_uv = (rows.anchor_xyz - plane.centre) @ basis
    window = np.floor((rows.t - rows.t[0]) / START_WINDOW_S).astype(int)
    ids, window = np.unique(window, return_inverse=True)
    n_win = len(ids)
    au = a_uv[rows.anchor]
    design = np.column_stack([-2.0 * au, np.ones(len(rows.r))])
    rhs = rows.r**2 - np.sum(au**2, axis=1)
    normal = np.zeros((n_win, 3, 3))
    grad = np.zeros((n_win, 3))
    np.add.at(normal, window, design[:, :, None] * design[:, None, :])
    np.add.at(grad, window, design * rhs[:, None])
    ok = np.abs(np.linalg.det(normal)) > 1e-6
    counts["start: windows without three anchors"] += int((~ok).sum())
    win_t = np.bincount(window, rows.t, minlength=n_win) / np.bincount(window, minlength=n_win)
    uvw = np.zeros((n_win, 3))
    if ok.any():
        uvw[ok] = np.linalg.solve(normal[ok], grad[ok][:, :, None])[:, :, 0]
        good = np.flatnonzero(ok)
        uvw = uvw[good[nearest_index(win_t[good], win_t)]]
    else:
        uvw[:, 2] = MIN_START_DZ_M**2
    h = np.maximum(
        np.sqrt(np.maximum(uvw[:, 2] - np.sum(uvw[:, :2] ** 2, axis=1), 0.0)), MIN_START_DZ_M
    )
    size = min(MEDIAN_WINDOWS, n_win)
    uv = median_filter(uvw[:, :2], size=(size, 1), mode="nearest")
    h = median_filter(h, size=size, mode="nearest")
    world = plane.centre + uv @ basis.T + sign * h[:, None] * plane.normal
    return world[nearest_index(win_t, rows.times)]


# -- the graph ---------------------------------------------------------------------------------


def point_graph(
    rows: PointRows,
    points: np.ndarray,
    config: EstimatorConfig,
    scales: np.ndarray,
    bounds: dict[int, float],
    solved: gtsam.Values | None = None,
    weights: np.ndarray | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    """The node's graph at sigma scales `scales` (NOISE_GROUPS' order) from positions
    `points`, with a height prior on each state in `bounds` (index -> height it is held at),
    its biases started where `solved` has them (else 0); and each whitened row's group (-1:
    priors, not fitted). Ranges have a Huber kernel, or with `weights` (each range's, from
    the NLOS mixture: `batchnlos.py`) a Gaussian of sigma over the weight's root."""
    cfg = config.anchored
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    labels: list[int] = []
    rot = gtsam.Rot3()
    for i, p in enumerate(points):
        values.insert(x_key(i), gtsam.Pose3(rot, np.asarray(p, float)))
    first = np.r_[[ROT_SIGMA] * 3, [FREE_SIGMA] * 3]
    graph.add(gtsam.PriorFactorPose3(x_key(0), gtsam.Pose3(rot, points[0]), _diag(first)))
    labels += [-1] * 6
    dt = np.maximum(np.diff(rows.times), MIN_STEP_S)
    zero = gtsam.Pose3()
    for i, step in enumerate(np.sqrt(dt).tolist()):  # a weak random walk: no state alone
        noise = _diag(np.r_[[ROT_SIGMA] * 3, [cfg.q_walk_m * step] * 3])
        graph.add(gtsam.BetweenFactorPose3(x_key(i), x_key(i + 1), zero, noise))
        labels += [-1] * 6
    q = cfg.q_acc * scales[0]
    for i in range(1, len(dt)):
        graph.add(acceleration_factor(i, float(dt[i - 1]), float(dt[i]), q))
        labels += [0, 0, 0]
    bound = _diag(np.r_[[FREE_SIGMA] * 5, [cfg.bound_sigma_m]])
    for i, z in sorted(bounds.items()):
        at = np.array([points[i][0], points[i][1], z])
        graph.add(gtsam.PriorFactorPose3(x_key(i), gtsam.Pose3(rot, at), bound))
        labels += [-1] * 6
    exact = gtsam.noiseModel.Isotropic.Sigma(3, config.anchor.exact_sigma_m)
    for j in rows.used_anchors:
        values.insert(l_key(j), rows.anchor_xyz[j])
        graph.add(gtsam.PriorFactorPoint3(l_key(j), rows.anchor_xyz[j], exact))
        labels += [-1, -1, -1]
    if cfg.calibrate:
        labels += _calibration_factors(rows, graph, values, config, scales[2], solved)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(config.range.kernel_k)
    noises: dict[float, gtsam.noiseModel.Base] = {}
    identity = gtsam.Pose3()
    sigmas = rows.sigma * scales[1]
    if weights is not None:
        sigmas = np.round(sigmas / np.sqrt(weights), 6)  # 1e-6 m: ranges share models
    for i, j, r, sigma_m in zip(
        (x_key(0) + rows.pose).tolist(),
        rows.anchor.tolist(),
        rows.r.tolist(),
        sigmas.tolist(),
        strict=True,
    ):
        robust = noises.get(sigma_m)
        if robust is None:
            white = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
            robust = noises[sigma_m] = (
                white if weights is not None else gtsam.noiseModel.Robust.Create(huber, white)
            )
        if cfg.calibrate:
            graph.add(
                gtsam.RangeFactorWithTransformBias3D(i, l_key(j), c_key(j), r, robust, identity)
            )
        else:
            graph.add(gtsam.RangeFactorWithTransform3D(i, l_key(j), r, robust, identity))
    labels += [1] * len(rows.r)
    return graph, values, np.array(labels, dtype=int)


def acceleration_factor(
    i: int, dt_before: float, dt_after: float, q: float
) -> gtsam.NonlinearFactor:
    """State i's change of velocity, (p[i+1] - p[i]) / dt_after - (p[i] - p[i-1]) /
    dt_before ~ N(0, q^2 (dt_before + dt_after) / 2): white acceleration, the constant-velocity
    model without velocity states. A linear factor on the states' translations (rows 3-5 of a
    Pose3's tangent, the rotations held at identity: exact at any point)."""
    rows = np.eye(6)[3:]
    before, after = 1.0 / dt_before, 1.0 / dt_after
    noise = gtsam.noiseModel.Isotropic.Sigma(3, q * math.sqrt(0.5 * (dt_before + dt_after)))
    linear = gtsam.JacobianFactor(
        x_key(i - 1),
        rows * before,
        x_key(i),
        -rows * (before + after),
        x_key(i + 1),
        rows * after,
        np.zeros(3),
        noise,
    )
    at_zero = gtsam.Values()
    for k in (i - 1, i, i + 1):
        at_zero.insert(x_key(k), gtsam.Pose3())
    return gtsam.LinearContainerFactor(linear, at_zero)


def _diag(sigmas: np.ndarray) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float))


def _calibration_factors(
    rows: PointRows,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    config: EstimatorConfig,
    link_scale: float,
    solved: gtsam.Values | None,
) -> list[int]:
    """Each anchor's bias and the node's, with their priors, and each link's tied to their
    sum (linear factors), as a body's are; returns their rows' groups."""

    def start(key: int) -> float:
        return solved.atDouble(key) if solved is not None and solved.exists(key) else 0.0

    cfg = config.anchored
    prior = gtsam.noiseModel.Isotropic.Sigma(1, cfg.bias_sigma_m)
    tie = gtsam.noiseModel.Isotropic.Sigma(1, cfg.link_sigma_m * link_scale)
    labels: list[int] = []
    values.insert(t_key(0), start(t_key(0)))
    graph.add(gtsam.PriorFactorDouble(t_key(0), 0.0, prior))
    labels.append(-1)
    for j in rows.used_anchors:
        values.insert(a_key(j), start(a_key(j)))
        graph.add(gtsam.PriorFactorDouble(a_key(j), 0.0, prior))
        values.insert(c_key(j), start(c_key(j)))
        graph.add(tie_factor(c_key(j), a_key(j), t_key(0), tie))
        labels += [-1, 2]
    return labels


def points_of(values: gtsam.Values, n: int) -> np.ndarray:
    return np.array([values.atPose3(x_key(i)).translation() for i in range(n)])


def range_residuals(rows: PointRows, values: gtsam.Values, calibrated: bool) -> np.ndarray:
    """Each range's residual at `values`: measured minus predicted (its link's bias in)."""
    p = points_of(values, len(rows.times))
    dist = np.linalg.norm(p[rows.pose] - rows.anchor_xyz[rows.anchor], axis=1)
    if calibrated:
        bias = np.zeros(len(rows.anchors))
        for j in rows.used_anchors:
            bias[j] = values.atDouble(c_key(j))
        dist = dist + bias[rows.anchor]
    return rows.r - dist


def solve_bounded(
    rows: PointRows,
    points: np.ndarray,
    config: EstimatorConfig,
    scales: np.ndarray,
    z_bounds: tuple[float | None, float | None],
    solved: gtsam.Values | None = None,
    weights: np.ndarray | None = None,
    relative_tol: float = 1e-6,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float], np.ndarray]:
    """The graph solved with its height bounds as a growing active set: each state past a
    bound gets a prior at it, kept (a state held at a bound that the data would pull back
    inside costs little there; releasing them made the set cycle, each cycle a long solve),
    until no state is past a bound or BOUND_ROUNDS. Returns the graph, its solution, the
    bound states and the row labels."""
    lo, hi = z_bounds
    bounds: dict[int, float] = {}
    n = len(rows.times)
    graph, values, labels = point_graph(rows, points, config, scales, bounds, solved, weights)
    values = solve(graph, values, n, relative_tol)
    for _ in range(BOUND_ROUNDS if lo is not None or hi is not None else 0):
        z = points_of(values, n)[:, 2]
        new = dict(bounds)
        if lo is not None:
            new.update(dict.fromkeys(np.flatnonzero(z < lo - BOUND_SLACK_M).tolist(), lo))
        if hi is not None:
            new.update(dict.fromkeys(np.flatnonzero(z > hi + BOUND_SLACK_M).tolist(), hi))
        if new == bounds:
            break
        bounds = new
        start = points_of(values, n)
        for i, z_bound in bounds.items():  # from the bound: LM's first step is not a leap
            start[i, 2] = z_bound
        graph, values, labels = point_graph(rows, start, config, scales, bounds, values, weights)
        values = solve(graph, values, n, relative_tol)
    return graph, values, bounds, labels


def fit_noise_scales(
    rows: PointRows,
    values: gtsam.Values,
    config: EstimatorConfig,
    bounds: dict[int, float],
    counts: Counter[str],
    weights: np.ndarray | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray, list[GroupScale]]:
    """Variance-component rounds from a solution at the declared sigmas (its bound states
    held), the graph solved again at each round's scales, until no scale moves by
    NOISE_SETTLED."""
    names = NOISE_GROUPS if config.anchored.calibrate else NOISE_GROUPS[:2]
    scales = np.ones(len(NOISE_GROUPS))
    found: list[GroupScale] = []
    n = len(rows.times)
    graph, values, labels = point_graph(
        rows, points_of(values, n), config, scales, bounds, values, weights
    )
    for _ in range(NOISE_ROUNDS):
        try:
            found = group_factors(graph, values, labels, names, chain=True)
        except RuntimeError:
            counts["noise scales not fitted (a singular system)"] += 1
            break
        new = scales.copy()
        new[: len(names)] = updated_scales(scales[: len(names)], found)
        settled = bool(np.all(np.abs(new / scales - 1.0) < NOISE_SETTLED))
        scales = new
        counts["noise scale rounds (variance components)"] += 1
        if settled:
            break
        graph, values, labels = point_graph(
            rows, points_of(values, n), config, scales, bounds, values, weights
        )
        values = solve(graph, values, n)
    return graph, values, scales, found
