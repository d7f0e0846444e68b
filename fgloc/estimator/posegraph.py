"""The offline smoother of a node that logs odometry: a planar pose graph solved whole.

A node with `odometry` records carries a heading, which the constant-velocity point chain
cannot: here it is a chain of GTSAM `Pose2` states, one per odometry step, joined by native
`BetweenFactorPose2` factors (the records' own sigmas), with its ranges to anchors as native
`RangeFactor2D` factors (Huber kernel) on the pose nearest each range in time.

1. Dead reckoning gives the path up to one unknown rigid motion (x, y, heading); a search
   over headings, each with a least-squares fit of x, y to the first ranges, places it.
2. Levenberg-Marquardt solves the whole graph.
3. The ranges' scale and bias (the tag's clock rate and antenna delay: Plaza's ranges run
   about 7 % long) are fitted to the solved distances by robust least squares, where the
   data determine them (odometry fixes the metric scale; the fit's own sigma says whether
   it is determined), the ranges corrected, and the graph solved again, until the scale
   settles: block-coordinate descent on the joint problem, native factors throughout.
4. The sigmas' scales, one per measurement type (odometry translation, odometry heading,
   range), fitted to the residuals by variance components (`variance.py`), and steps 2-3
   again at the fitted scales, until they settle: the declared sigmas are starting values.
5. Marginals from the final solution, every `covariance_every_s`, the nearest for the rest,
   scaled by the solution's variance factor (its cost per degree of freedom, when above 1:
   a log's odometry sigmas of 1 mm per step are the encoder's, not the wheels' slip) and
   by the persistence of its range errors in time (`correlation.py`).

Planar: heights are the anchors' mean height and are not estimated (their variance in the
reported covariance is `UNKNOWN_VAR_M2`). Ranges from the node to nodes that are not anchors
are counted and not used.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.optimize import least_squares

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Odometry, Range, mat3, vec3
from fgloc.core.results import NodeStatus
from fgloc.core.timebase import elapsed_reaches, nearest_index
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.variance import (
    GroupScale,
    group_factors,
    noise_report,
    robust_line,
    updated_scales,
    variance_factor,
)

UNKNOWN_VAR_M2 = 1e6  # a height that is not estimated
ALIGN_RANGES = 300  # ranges of the start of the log that place the dead-reckoned path
HEADING_STEPS = 72  # 5 degrees apart
SCALE_ROUNDS = 6  # range scale and bias re-fitted at most this often
SCALE_SETTLED = 1e-4  # a change of scale below this ends the refits
MIN_SCALE_RANGES = 20  # fewer ranges keep scale 1 and bias 0
MAX_SCALE_SIGMA = 0.01  # a scale this uncertain is not determined: not applied
GAP_SIGMA_MPS = 1.0  # odometry missing between two records: so much motion per second
GAP_SIGMA_RADPS = 0.5  # and so much turning
NOISE_GROUPS = ("odometry_xy", "odometry_yaw", "range")  # sigma scales fitted, in this order
NOISE_ROUNDS = 25  # variance-component rounds at most
NOISE_SETTLED = 0.01  # a round that moves no scale by more than this (relative) ends them


@dataclass
class RangeCalibration:
    """Measured range = scale * true distance + bias (m), per anchor, with sigmas."""

    scale: float = 1.0
    bias_m: float = 0.0
    scale_sigma: float = math.inf
    bias_sigma_m: float = math.inf
    applied: bool = False


@dataclass
class PoseGraphResult:
    estimates: list[Estimate]
    status: NodeStatus
    counts: Counter[str] = field(default_factory=Counter)
    calibration: dict[str, RangeCalibration] = field(default_factory=dict)

    def calibration_note(self) -> str:
        """One line for status.json: the range scale and bias fitted, or that none was."""
        applied = [c for c in self.calibration.values() if c.applied]
        if not applied:
            return f"'{self.status.node_id}': no range scale or bias fitted (not determined)"
        c = applied[0]
        return (
            f"'{self.status.node_id}': ranges fitted as {c.scale:.4f} (+-{c.scale_sigma:.4f}) x "
            f"distance + {c.bias_m:.3f} (+-{c.bias_sigma_m:.3f}) m, and corrected"
        )


@dataclass
class _Chain:
    times: np.ndarray  # pose times
    steps: list[tuple[gtsam.Pose2, np.ndarray]]  # odometry between pose i and i + 1, sigmas
    ranges: list[tuple[int, str, float, float]]  # (pose index, anchor, range, sigma)


def smooth_odometry_node(
    node_id: str,
    odometry: Sequence[Odometry],
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
) -> PoseGraphResult:
    """The node's poses from its odometry and its ranges to anchors, solved whole."""
    counts: Counter[str] = Counter()
    chain = _build_chain(node_id, odometry, ranges, world_anchors, config, counts)
    status = NodeStatus(node_id, "pending", first_t=float(chain.times[0]))
    status.measurements = len(odometry) + len(chain.ranges)
    if len(chain.ranges) < 3 or len({a for _, a, _, _ in chain.ranges}) < 2:
        status.reason = "not localisable: fewer than 3 ranges to 2 anchors over the log"
        return PoseGraphResult([], status, counts)
    dead_reckoned = _dead_reckon(chain)
    start = _align(dead_reckoned, chain, world_anchors)
    poses = [start.compose(p) for p in dead_reckoned]
    calibration = {a: RangeCalibration() for a in world_anchors}
    scales = np.ones(len(NOISE_GROUPS))
    graph, values = _calibrated(chain, world_anchors, poses, calibration, config, scales, counts)
    if config.batch.noise_scales:
        graph, values, scales, found = _fit_noise_scales(
            chain, world_anchors, values, calibration, config, counts
        )
        status.calibration["noise_scale"] = noise_report(NOISE_GROUPS, scales, found)
    persistence = _persistence(
        node_id, chain, values, world_anchors, calibration, config, float(scales[2])
    )
    estimates = _estimates(node_id, chain, graph, values, world_anchors, config, persistence)
    status.state, status.reason = "tracking", "smoothed as a pose graph (odometry and ranges)"
    status.last_t = float(chain.times[-1])
    return PoseGraphResult(estimates, status, counts, calibration)


def _fit_noise_scales(
    chain: _Chain,
    world_anchors: dict[str, np.ndarray],
    values: gtsam.Values,
    calibration: dict[str, RangeCalibration],
    config: EstimatorConfig,
    counts: Counter[str],
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray, list[GroupScale]]:
    """Variance-component rounds from the solution at the declared sigmas: the groups'
    factors at the solution, the scales moved by them, the range calibration refitted once
    and the graph solved again, until no scale moves by NOISE_SETTLED; then the solve with
    the range calibration settled at the final scales."""
    scales = np.ones(len(NOISE_GROUPS))
    found: list[GroupScale] = []
    graph, values, labels = _graph(
        chain, world_anchors, _poses(values, chain), calibration, config, scales
    )  # the solution's poses, with the anchors where they were surveyed
    for _ in range(NOISE_ROUNDS):
        try:
            found = group_factors(graph, values, labels, NOISE_GROUPS)
        except RuntimeError:
            counts["noise scales not fitted (a singular system)"] += 1
            break
        new = updated_scales(scales, found)
        settled = bool(np.all(np.abs(new / scales - 1.0) < NOISE_SETTLED))
        scales = new
        counts["noise scale rounds (variance components)"] += 1
        if settled:
            break
        _refit_calibration(chain, world_anchors, values, calibration, float(scales[2]))
        poses = _poses(values, chain)
        graph, values, labels = _graph(chain, world_anchors, poses, calibration, config, scales)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params()).optimize()
    poses = _poses(values, chain)
    graph, values = _calibrated(chain, world_anchors, poses, calibration, config, scales, counts)
    return graph, values, scales, found


def _calibrated(
    chain: _Chain,
    world_anchors: dict[str, np.ndarray],
    poses: list[gtsam.Pose2],
    calibration: dict[str, RangeCalibration],
    config: EstimatorConfig,
    scales: np.ndarray,
    counts: Counter[str],
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The graph solved from `poses` at sigma scales `scales`, then the range scale and bias
    re-fitted and the graph solved again until the scale settles."""
    graph, values, _ = _graph(chain, world_anchors, poses, calibration, config, scales)
    values = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params()).optimize()
    for _ in range(SCALE_ROUNDS):
        moved = _refit_calibration(chain, world_anchors, values, calibration, float(scales[2]))
        counts["range calibration refits"] += 1
        poses = _poses(values, chain)
        graph, values, _ = _graph(chain, world_anchors, poses, calibration, config, scales)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params()).optimize()
        if moved < SCALE_SETTLED:
            break
    return graph, values


# -- building ---------------------------------------------------------------------------------


def _build_chain(
    node_id: str,
    odometry: Sequence[Odometry],
    ranges: Sequence[Range],
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
    counts: Counter[str],
) -> _Chain:
    odo = _without_overlaps(sorted(odometry, key=lambda o: o.t), counts)
    times = [odo[0].t0] + [o.t for o in odo]
    steps = []
    for prev_t, o in zip(times[:-1], odo, strict=True):
        delta = gtsam.Pose2(o.delta[0], o.delta[1], o.dyaw or 0.0)
        step_sigma = np.broadcast_to(np.asarray(o.sigma if o.sigma is not None else 0.05), (3,))
        sigma_yaw = o.sigma_yaw if o.sigma_yaw is not None else 0.01
        gap_s = max(o.t0 - prev_t, 0.0)  # records missing between the two
        gap = np.array([GAP_SIGMA_MPS, GAP_SIGMA_MPS, GAP_SIGMA_RADPS]) * gap_s
        steps.append((delta, np.hypot([step_sigma[0], step_sigma[1], sigma_yaw], gap)))
    t_arr = np.asarray(times)
    longest_step_s = 2.0 * float(np.median(np.diff(t_arr))) if len(t_arr) > 2 else math.inf
    attached = []
    for r in ranges:
        other = r.b if r.a == node_id else r.a
        if other not in world_anchors:
            counts["unused: range from an odometry node to a node that is not an anchor"] += 1
            continue
        j = int(np.searchsorted(t_arr, r.t - 1e-6))
        if not _covered(t_arr, j, r.t, longest_step_s):
            counts["unused: range outside the node's odometry (or in a gap of it)"] += 1
            continue
        i = int(np.clip(j, 1, len(t_arr) - 1))
        i = i if abs(t_arr[i] - r.t) < abs(t_arr[i - 1] - r.t) else i - 1
        sigma = config.range.sigma_of(r.sigma)
        attached.append((i, other, r.range, sigma))
        counts["used: range (pose graph)"] += 1
    counts["used: odometry (pose graph)"] += len(odo)
    return _Chain(t_arr, steps, attached)


def _covered(t_arr: np.ndarray, j: int, t: float, longest_step_s: float) -> bool:
    """`t` (at or before pose `j`) lies within the odometry, not in a gap of it."""
    if j < len(t_arr) and abs(t_arr[j] - t) <= 1e-6:
        return True
    return 0 < j < len(t_arr) and t_arr[j] - t_arr[j - 1] <= longest_step_s


def _without_overlaps(odo: list[Odometry], counts: Counter[str]) -> list[Odometry]:
    """Odometry in time order, a record starting before the previous one ended dropped (a
    log that repeats itself would otherwise drive the path twice)."""
    kept: list[Odometry] = []
    for o in odo:
        if kept and o.t0 < kept[-1].t - 1e-6:
            counts["unused: odometry overlapping the previous record"] += 1
            continue
        kept.append(o)
    return kept


def _dead_reckon(chain: _Chain) -> list[gtsam.Pose2]:
    poses = [gtsam.Pose2()]
    for delta, _ in chain.steps:
        poses.append(poses[-1].compose(delta))
    return poses


def _align(
    dead_reckoned: list[gtsam.Pose2], chain: _Chain, world_anchors: dict[str, np.ndarray]
) -> gtsam.Pose2:
    """The start pose that best fits the first ranges: a heading search, x and y by robust
    least squares from the anchors' centroid for each heading."""
    first = chain.ranges[:ALIGN_RANGES]
    odom_xy = np.array([[dead_reckoned[i].x(), dead_reckoned[i].y()] for i, _, _, _ in first])
    anchor_xy = np.array([world_anchors[a][:2] for _, a, _, _ in first])
    measured = np.array([r for _, _, r, _ in first])
    centroid = np.mean([p[:2] for p in world_anchors.values()], axis=0)
    best: tuple[float, gtsam.Pose2] | None = None
    for heading in np.linspace(0.0, 2 * np.pi, HEADING_STEPS, endpoint=False):
        c, s = np.cos(heading), np.sin(heading)
        rotated = odom_xy @ np.array([[c, s], [-s, c]])

        def residual(xy: np.ndarray, rotated: np.ndarray = rotated) -> np.ndarray:
            return np.linalg.norm(rotated + xy - anchor_xy, axis=1) - measured

        fit = least_squares(residual, centroid, loss="soft_l1", f_scale=2.0)
        if best is None or fit.cost < best[0]:
            best = (float(fit.cost), gtsam.Pose2(fit.x[0], fit.x[1], heading))
    assert best is not None
    return best[1]


def _graph(
    chain: _Chain,
    world_anchors: dict[str, np.ndarray],
    poses: list[gtsam.Pose2],
    calibration: dict[str, RangeCalibration],
    config: EstimatorConfig,
    scales: np.ndarray,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    """The pose graph at sigma scales `scales` (NOISE_GROUPS' order), its start, and the
    group of each of its whitened rows (-1: the anchors' priors)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    labels: list[int] = []
    for i, pose in enumerate(poses):
        values.insert(_pose_key(i), pose)
    odo_scale = np.array([scales[0], scales[0], scales[1]])
    for i, (delta, sigmas) in enumerate(chain.steps):
        odo_noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas * odo_scale)
        graph.add(gtsam.BetweenFactorPose2(_pose_key(i), _pose_key(i + 1), delta, odo_noise))
        labels += [0, 0, 1]
    anchor_keys = {a: gtsam.symbol("b", n) for n, a in enumerate(sorted(world_anchors))}
    exact = gtsam.noiseModel.Isotropic.Sigma(2, config.anchor.exact_sigma_m)
    for a, key in anchor_keys.items():
        values.insert(key, np.asarray(world_anchors[a][:2], float))
        graph.add(gtsam.PriorFactorPoint2(key, np.asarray(world_anchors[a][:2], float), exact))
        labels += [-1, -1]
    k = config.range.kernel_k
    for i, a, r, sigma in chain.ranges:
        cal = calibration[a]
        corrected = (r - cal.bias_m) / cal.scale if cal.applied else r
        white: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(
            1, sigma * scales[2] / (cal.scale if cal.applied else 1.0)
        )
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), white)
        graph.add(gtsam.RangeFactor2D(_pose_key(i), anchor_keys[a], corrected, noise))
        labels.append(2)
    return graph, values, np.array(labels, dtype=int)


def _pose_key(i: int) -> int:
    return int(gtsam.symbol("x", i))


def _poses(values: gtsam.Values, chain: _Chain) -> list[gtsam.Pose2]:
    return [values.atPose2(_pose_key(i)) for i in range(len(chain.times))]


def _lm_params() -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-6)
    return params


# -- range calibration ------------------------------------------------------------------------


def _refit_calibration(
    chain: _Chain,
    world_anchors: dict[str, np.ndarray],
    values: gtsam.Values,
    calibration: dict[str, RangeCalibration],
    sigma_scale: float = 1.0,
) -> float:
    """One scale and bias for all anchors (the tag's clock rate and antenna delay), fitted
    by Huber IRLS to the solved distances; returns the change of scale. Applied when its
    sigma shows it determined. (Measured on Plaza1: one scale and bias per anchor, fitted
    the same way, traded the biases against the path and ended at 1.42 m RMSE; the common
    pair gives 0.36 m.)"""
    rows = chain.ranges
    if len(rows) < MIN_SCALE_RANGES:
        return 0.0
    xy = np.array(
        [[values.atPose2(_pose_key(i)).x(), values.atPose2(_pose_key(i)).y()] for i, *_ in rows]
    )
    anchor_xy = np.array([world_anchors[a][:2] for _, a, _, _ in rows])
    dist = np.linalg.norm(xy - anchor_xy, axis=1)
    measured = np.array([r for _, _, r, _ in rows])
    sigma = np.array([s for *_, s in rows]) * sigma_scale
    try:
        scale, bias, cov = robust_line(dist, measured, sigma)
    except np.linalg.LinAlgError:  # one distance only (a parked node): nothing to fit
        return 0.0
    scale_sigma, bias_sigma = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))
    if not scale_sigma <= MAX_SCALE_SIGMA:
        return 0.0
    moved = 0.0
    for cal in calibration.values():
        moved = max(moved, abs(scale - cal.scale))
        cal.scale, cal.bias_m, cal.applied = scale, bias, True
        cal.scale_sigma, cal.bias_sigma_m = scale_sigma, bias_sigma
    return moved


# -- results ----------------------------------------------------------------------------------


def _estimates(
    node_id: str,
    chain: _Chain,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    world_anchors: dict[str, np.ndarray],
    config: EstimatorConfig,
    persistence: float = 1.0,
) -> list[Estimate]:
    z_m = float(np.mean([p[2] for p in world_anchors.values()]))
    covs = _marginals(chain, graph, values, config)
    if covs is not None:
        covs = [persistence * c for c in covs]
    out = []
    for i, t in enumerate(chain.times):
        pose = values.atPose2(_pose_key(i))
        cov = np.full((3, 3), 0.0)
        if covs is not None:
            cov[:2, :2] = covs[i][:2, :2]
        cov[2, 2] = UNKNOWN_VAR_M2
        out.append(
            Estimate(
                t=float(t),
                id=node_id,
                xyz=vec3(np.array([pose.x(), pose.y(), z_m])),
                cov=mat3(cov) if covs is not None else None,
                yaw=float(pose.theta()),
            )
        )
    return out


def _persistence(
    node_id: str,
    chain: _Chain,
    values: gtsam.Values,
    world_anchors: dict[str, np.ndarray],
    calibration: dict[str, RangeCalibration],
    config: EstimatorConfig,
    sigma_scale: float = 1.0,
) -> float:
    """How much the range errors' persistence in time inflates the node's covariance: the
    AR(1) factor of its residuals at the final solution, per link (`correlation.py`)."""
    correlation = ResidualCorrelation(config.range.kernel_k)
    for i, a, r, sigma in sorted(chain.ranges, key=lambda row: chain.times[row[0]]):
        cal = calibration[a]
        corrected = (r - cal.bias_m) / cal.scale if cal.applied else r
        pose = values.atPose2(_pose_key(i))
        dist = float(np.hypot(pose.x() - world_anchors[a][0], pose.y() - world_anchors[a][1]))
        correlation.observe(node_id, a, corrected - dist, sigma * sigma_scale)
    return correlation.variance_factor(node_id)


def _marginals(
    chain: _Chain,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    config: EstimatorConfig,
) -> list[np.ndarray] | None:
    """Pose marginals (3x3, world x, y and heading) every `covariance_every_s`, the nearest
    for every other pose; None when covariances are off or the system is singular."""
    if not config.batch.covariance:
        return None
    try:
        marginals = gtsam.Marginals(graph, values)
        return _picked_marginals(chain, values, marginals, graph, config)
    except RuntimeError:  # an indeterminate system: estimates without covariances
        return None


def _picked_marginals(
    chain: _Chain,
    values: gtsam.Values,
    marginals: gtsam.Marginals,
    graph: gtsam.NonlinearFactorGraph,
    config: EstimatorConfig,
) -> list[np.ndarray]:
    factor = variance_factor(graph, values)
    step = config.batch.covariance_every_s
    picked_t: list[float] = []
    picked: list[np.ndarray] = []
    for i, t in enumerate(chain.times):
        if not picked_t or elapsed_reaches(picked_t[-1], float(t), step):
            pose = values.atPose2(_pose_key(i))
            local = np.asarray(marginals.marginalCovariance(_pose_key(i)))
            rot = np.eye(3)
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            rot[:2, :2] = [[c, -s], [s, c]]  # Pose2 marginals are in the body frame
            picked_t.append(float(t))
            picked.append(factor * (rot @ local @ rot.T))
    return [picked[j] for j in nearest_index(np.asarray(picked_t), chain.times)]
