"""The rigid-body smoother's graph (`bodies.py`): its start, its factors, and the fit of its
sigmas' scales. See `bodies.py` for the model."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.ndimage import median_filter

from fgloc.core.config import EstimatorConfig
from fgloc.core.timebase import nearest_index
from fgloc.estimator.spans import span_window
from fgloc.estimator.variance import GroupScale, group_factors, updated_scales

NOISE_GROUPS = ("motion_xy", "motion_yaw", "range", "link_bias")
NOISE_ROUNDS = 25
NOISE_SETTLED = 0.01
MEDIAN_POSES = 11  # the start's running median
HEADING_SPREAD_M = 1e-3  # tags closer than this to their mean: no heading from them
MIN_STEP_S = 1e-3  # the random walk's shortest interval


@dataclass
class BodyTags:
    """A body's tags and their offsets (m, body frame), and its height where declared."""

    body_id: str
    offsets: dict[str, np.ndarray] = field(default_factory=dict)
    z: float | None = None

    def mean_offset(self) -> np.ndarray:
        return np.mean([o[:2] for o in self.offsets.values()], axis=0)

    @property
    def heading_determined(self) -> bool:
        """Whether its tags are apart (more than `HEADING_SPREAD_M` from their mean): tags at
        one point carry no heading."""
        mean = self.mean_offset()
        return any(
            float(np.linalg.norm(o[:2] - mean)) > HEADING_SPREAD_M for o in self.offsets.values()
        )


@dataclass
class BodyRows:
    """The body's ranges as arrays, in time order: time, pose index, tag index, anchor index,
    horizontal range, its sigma."""

    times: np.ndarray  # pose times
    t: np.ndarray  # each range's
    pose: np.ndarray
    tag: np.ndarray
    anchor: np.ndarray
    h: np.ndarray
    sigma: np.ndarray
    tags: list[str]
    anchors: list[str]
    offsets: np.ndarray  # (tags, 2)
    anchor_xy: np.ndarray  # (anchors, 2)

    def between(self, t0: float, t1: float) -> BodyRows:
        """The ranges from `t0` to `t1` (inclusive), their poses numbered from 0."""
        keep, first, last = span_window(self.t, self.pose, t0, t1)
        return BodyRows(
            self.times[first:last],
            self.t[keep],
            self.pose[keep] - first,
            self.tag[keep],
            self.anchor[keep],
            self.h[keep],
            self.sigma[keep],
            self.tags,
            self.anchors,
            self.offsets,
            self.anchor_xy,
        )

    @property
    def links(self) -> np.ndarray:
        return self.tag * len(self.anchors) + self.anchor


# -- the start ---------------------------------------------------------------------------------


def start_poses(rows: BodyRows, counts: Counter[str]) -> list[gtsam.Pose2]:
    """Each pose from its tags' multilaterated positions (see the module's step 1)."""
    n, n_tags = len(rows.times), len(rows.tags)
    tag_xy = np.full((n, n_tags, 2), np.nan)
    for k in range(n_tags):
        mine = rows.tag == k
        a_xy = rows.anchor_xy[rows.anchor[mine]]
        design = np.column_stack([-2.0 * a_xy, np.ones(int(mine.sum()))])
        rhs = rows.h[mine] ** 2 - np.sum(a_xy**2, axis=1)
        idx = rows.pose[mine]
        normal = np.zeros((n, 3, 3))
        grad = np.zeros((n, 3))
        np.add.at(normal, idx, design[:, :, None] * design[:, None, :])
        np.add.at(grad, idx, design * rhs[:, None])
        ok = np.abs(np.linalg.det(normal)) > 1e-6
        solved = np.linalg.solve(normal[ok], grad[ok][:, :, None])[:, :2, 0]
        tag_xy[ok, k] = solved
    have = ~np.isnan(tag_xy[:, :, 0])
    # a pose from one tag: its heading unknown, the tag taken at the body's origin
    xy = np.full((n, 2), np.nan)
    theta = np.full(n, np.nan)
    w = have.astype(float)
    count = w.sum(axis=1)
    two = count >= 2
    o_bar = (w[:, :, None] * rows.offsets[None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    q = np.nan_to_num(tag_xy)
    q_bar = (w[:, :, None] * q).sum(axis=1) / np.maximum(count, 1)[:, None]
    do = rows.offsets[None] - o_bar[:, None]
    dq = q - q_bar[:, None]
    h00 = (w * do[..., 0] * dq[..., 0]).sum(1)
    h11 = (w * do[..., 1] * dq[..., 1]).sum(1)
    h01 = (w * do[..., 0] * dq[..., 1]).sum(1)
    h10 = (w * do[..., 1] * dq[..., 0]).sum(1)
    theta[two] = np.arctan2(h01 - h10, h00 + h11)[two]
    c, s = np.cos(theta), np.sin(theta)
    rotated = np.column_stack(
        [c * o_bar[:, 0] - s * o_bar[:, 1], s * o_bar[:, 0] + c * o_bar[:, 1]]
    )
    xy[two] = (q_bar - rotated)[two]
    counts["start: poses without two multilaterated tags"] += int((~two).sum())
    if not two.any():
        xy[:] = rows.anchor_xy.mean(axis=0)
        theta[:] = 0.0
    else:
        xy, theta = _filled(xy, theta, two)
    size = min(MEDIAN_POSES, n)
    xy = median_filter(xy, size=(size, 1), mode="nearest")
    unwrapped = median_filter(np.unwrap(theta), size=size, mode="nearest")
    return [
        gtsam.Pose2(float(x), float(y), float(a)) for (x, y), a in zip(xy, unwrapped, strict=True)
    ]


def _filled(xy: np.ndarray, theta: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses without a start take the nearest one's."""
    good = np.flatnonzero(ok)
    nearest = good[nearest_index(good.astype(float), np.arange(len(ok), dtype=float))]
    return xy[nearest], theta[nearest]


# -- the graph ---------------------------------------------------------------------------------


def body_graph(
    rows: BodyRows,
    poses: list[gtsam.Pose2],
    config: EstimatorConfig,
    scales: np.ndarray,
    solved: gtsam.Values | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    """The body's graph at sigma scales `scales` (NOISE_GROUPS' order), its start (the
    biases where `solved` has them, else 0), and each whitened row's group (-1: priors, not
    fitted)."""
    cfg = config.body
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    labels: list[int] = []
    for i, pose in enumerate(poses):
        values.insert(x_key(i), pose)
    dt = np.maximum(np.diff(rows.times), MIN_STEP_S)
    zero = gtsam.Pose2()
    for i, step in enumerate(np.sqrt(dt)):
        sig = np.array([cfg.q_xy * scales[0], cfg.q_xy * scales[0], cfg.q_yaw * scales[1]])
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig * step)
        graph.add(gtsam.BetweenFactorPose2(x_key(i), x_key(i + 1), zero, noise))
        labels += [0, 0, 1]
    exact = gtsam.noiseModel.Isotropic.Sigma(2, config.anchor.exact_sigma_m)
    for j, xy in enumerate(rows.anchor_xy):
        values.insert(l_key(j), xy)
        graph.add(gtsam.PriorFactorPoint2(l_key(j), xy, exact))
        labels += [-1, -1]
    if cfg.calibrate:
        labels += _calibration_factors(
            rows, graph, values, cfg.bias_sigma_m, cfg.link_sigma_m * scales[3], solved
        )
    huber = gtsam.noiseModel.mEstimator.Huber.Create(config.range.kernel_k)
    body_t_tag = [gtsam.Pose2(float(o[0]), float(o[1]), 0.0) for o in rows.offsets]
    noises: dict[float, gtsam.noiseModel.Base] = {}  # one model per sigma: most share one
    for i, k, j, link, h, sigma_m in zip(
        (x_key(0) + rows.pose).tolist(),
        rows.tag.tolist(),
        (l_key(0) + rows.anchor).tolist(),
        (c_key(0) + rows.links).tolist(),
        rows.h.tolist(),
        (rows.sigma * scales[2]).tolist(),
        strict=True,
    ):
        robust = noises.get(sigma_m)
        if robust is None:
            white = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
            robust = noises[sigma_m] = gtsam.noiseModel.Robust.Create(huber, white)
        if cfg.calibrate:
            graph.add(gtsam.RangeFactorWithTransformBias2D(i, j, link, h, robust, body_t_tag[k]))
        else:
            graph.add(gtsam.RangeFactorWithTransform2D(i, j, h, robust, body_t_tag[k]))
    labels += [2] * len(rows.h)
    return graph, values, np.array(labels, dtype=int)


def _calibration_factors(
    rows: BodyRows,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    bias_sigma: float,
    link_sigma: float,
    solved: gtsam.Values | None,
) -> list[int]:
    """Anchor and tag biases with their priors, each used link's bias tied to their sum
    (linear factors); returns their rows' groups."""

    def start(key: int) -> float:
        return solved.atDouble(key) if solved is not None and solved.exists(key) else 0.0

    prior = gtsam.noiseModel.Isotropic.Sigma(1, bias_sigma)
    labels: list[int] = []
    for j in range(len(rows.anchors)):
        values.insert(a_key(j), start(a_key(j)))
        graph.add(gtsam.PriorFactorDouble(a_key(j), 0.0, prior))
        labels.append(-1)
    for k in range(len(rows.tags)):
        values.insert(t_key(k), start(t_key(k)))
        graph.add(gtsam.PriorFactorDouble(t_key(k), 0.0, prior))
        labels.append(-1)
    tie = gtsam.noiseModel.Isotropic.Sigma(1, link_sigma)
    n_anchors = len(rows.anchors)
    for link in sorted(set(rows.links.tolist())):
        k, j = divmod(link, n_anchors)
        values.insert(c_key(link), start(c_key(link)))
        graph.add(tie_factor(c_key(link), a_key(j), t_key(k), tie))
        labels.append(3)
    return labels


def tie_factor(
    link: int, anchor: int, tag: int, noise: gtsam.noiseModel.Diagonal
) -> gtsam.NonlinearFactor:
    """A link's bias tied to its anchor's and its tag's, c - beta - gamma ~ noise: a linear
    factor (exact at any linearisation point), on the three keys given."""
    one = np.ones((1, 1))
    linear = gtsam.JacobianFactor(link, one, anchor, -one, tag, -one, np.zeros(1), noise)
    at_zero = gtsam.Values()
    for key in (link, anchor, tag):
        at_zero.insert(key, 0.0)
    return gtsam.LinearContainerFactor(linear, at_zero)


def x_key(i: int) -> int:
    return int(gtsam.symbol("x", i))


def l_key(j: int) -> int:
    return int(gtsam.symbol("l", j))


def a_key(j: int) -> int:
    return int(gtsam.symbol("a", j))


def t_key(k: int) -> int:
    return int(gtsam.symbol("t", k))


def c_key(link: int) -> int:
    return int(gtsam.symbol("c", link))


def solve(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    n_poses: int,
    relative_tol: float = 1e-6,
) -> gtsam.Values:
    """Levenberg-Marquardt, eliminating the poses in time order and then the few unknowns
    every range shares (anchors, biases): GTSAM's default COLAMD ordering took 13 s on a
    graph of 310,000 ranges (LIAS mid), this one 0.2 s, and the solve 7 s either way."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(relative_tol)
    ordering = gtsam.Ordering()
    poses = [x_key(i) for i in range(n_poses)]
    for key in poses:
        ordering.push_back(key)
    for key in sorted(set(graph.keys()) - set(poses)):
        ordering.push_back(key)
    params.setOrdering(ordering)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()


def poses_of(values: gtsam.Values, n: int) -> list[gtsam.Pose2]:
    return [values.atPose2(x_key(i)) for i in range(n)]


def fit_noise_scales(
    rows: BodyRows, values: gtsam.Values, config: EstimatorConfig, counts: Counter[str]
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray, list[GroupScale]]:
    """Variance-component rounds from the solution at the declared sigmas, the graph solved
    again at each round's scales, until no scale moves by NOISE_SETTLED."""
    names = NOISE_GROUPS if config.body.calibrate else NOISE_GROUPS[:3]
    scales = np.ones(len(NOISE_GROUPS))
    found: list[GroupScale] = []
    n = len(rows.times)
    graph, values, labels = body_graph(rows, poses_of(values, n), config, scales, values)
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
        graph, values, labels = body_graph(rows, poses_of(values, n), config, scales, values)
        values = solve(graph, values, n)
    return graph, values, scales, found
