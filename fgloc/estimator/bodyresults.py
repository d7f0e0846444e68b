"""The rigid-body smoother's results (`bodies.py`): marginals, the calibration's report, the
persistence of the range errors, and the estimates."""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Mat3, mat3, vec3
from fgloc.core.timebase import elapsed_reaches, nearest_index
from fgloc.estimator.bodygraph import BodyRows, BodyTags, a_key, c_key, t_key, x_key
from fgloc.estimator.correlation import ResidualCorrelation
from fgloc.estimator.variance import marginal_covariances, variance_factor

UNKNOWN_VAR_M2 = 1e6  # a height that is not known
DECLARED_VAR_M2 = 1e-6  # a height the records give


@dataclass
class Covariances:
    poses: list[np.ndarray] | None  # 3x3 (x, y, heading), world frame, every pose
    biases: dict[int, float]  # key -> marginal variance


def marginals(
    rows: BodyRows, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, config: EstimatorConfig
) -> Covariances:
    """The biases' marginal variances (with `body.calibrate`), and the poses' covariances every
    `batch.covariance_every_s` (with `batch.covariance`), the nearest for the others."""
    bias_keys = []
    if config.body.calibrate:
        bias_keys = [a_key(j) for j in range(len(rows.anchors))]
        bias_keys += [t_key(k) for k in range(len(rows.tags))]
        bias_keys += [c_key(link) for link in sorted(set(rows.links.tolist()))]
    picked: list[int] = []
    if config.batch.covariance:
        for i, t in enumerate(rows.times):
            if not picked or elapsed_reaches(
                float(rows.times[picked[-1]]), float(t), config.batch.covariance_every_s
            ):
                picked.append(i)
    if not bias_keys and not picked:
        return Covariances(None, {})
    try:
        blocks = marginal_covariances(
            graph, values, bias_keys + [x_key(i) for i in picked], chain=True
        )
    except RuntimeError:  # an indeterminate system: estimates without covariances
        return Covariances(None, {})
    biases = {key: float(b[0, 0]) for key, b in zip(bias_keys, blocks, strict=False)}
    if not picked:
        return Covariances(None, biases)
    factor = variance_factor(graph, values)
    covs = []
    for i, local in zip(picked, blocks[len(bias_keys) :], strict=True):
        theta = values.atPose2(x_key(i)).theta()
        rot = np.eye(3)
        c, s = math.cos(theta), math.sin(theta)
        rot[:2, :2] = [[c, -s], [s, c]]  # Pose2 marginals are in the body frame
        covs.append(factor * (rot @ local @ rot.T))
    at = nearest_index(rows.times[picked], rows.times)
    return Covariances([covs[j] for j in at], biases)


def bias_report(
    rows: BodyRows, values: gtsam.Values, covs: Covariances, config: EstimatorConfig
) -> dict[str, object]:
    """status.json's `calibration.range_bias`: each link's bias with its sigma, and whether
    the data told more of it than its prior; each anchor's and tag's too, never determined:
    ranges give each link's sum, and one offset moves between the anchors and the tags
    freely (their priors alone hold it)."""
    prior_var = config.body.bias_sigma_m**2

    def entry(key: int, prior: float | None) -> dict[str, float | bool | None]:
        return bias_entry(values, key, covs.biases.get(key), prior)

    n_anchors = len(rows.anchors)
    link_prior = prior_var * 2 + config.body.link_sigma_m**2
    return {
        "split": "an anchor's and a tag's share of a link's bias: under their priors only",
        "anchors": {a: entry(a_key(j), None) for j, a in enumerate(rows.anchors)},
        "tags": {t: entry(t_key(k), None) for k, t in enumerate(rows.tags)},
        "links": {
            f"{rows.tags[link // n_anchors]}-{rows.anchors[link % n_anchors]}": entry(
                c_key(link), link_prior
            )
            for link in sorted(set(rows.links.tolist()))
        },
    }


def bias_entry(
    values: gtsam.Values, key: int, var: float | None, prior_var: float | None
) -> dict[str, float | bool | None]:
    """One bias in status.json: its value, its sigma, and whether the data told more of it
    than its prior (the posterior variance under half the prior's; never without a prior)."""
    return {
        "bias_m": round(values.atDouble(key), 4),
        "sigma_m": None if var is None else round(math.sqrt(var), 4),
        "determined": prior_var is not None and var is not None and var < 0.5 * prior_var,
    }


def persistence(
    body_id: str, rows: BodyRows, values: gtsam.Values, config: EstimatorConfig, sigma_scale: float
) -> float:
    """How much the range errors' persistence in time inflates the body's covariance: the
    AR(1) factor of its residuals at the solution, per link (`correlation.py`)."""
    residual = _residuals(rows, values, config.body.calibrate)
    correlation = ResidualCorrelation(config.range.kernel_k)
    for k, j, r, s in zip(
        rows.tag.tolist(),
        rows.anchor.tolist(),
        residual.tolist(),
        (rows.sigma * sigma_scale).tolist(),
        strict=True,
    ):
        correlation.observe(body_id, f"{rows.tags[k]}|{rows.anchors[j]}", r, s)
    return correlation.variance_factor(body_id)


def _residuals(rows: BodyRows, values: gtsam.Values, calibrated: bool) -> np.ndarray:
    """Each range's residual at the solution (m, measured minus predicted)."""
    n = len(rows.times)
    p = np.array(
        [
            [
                values.atPose2(x_key(i)).x(),
                values.atPose2(x_key(i)).y(),
                values.atPose2(x_key(i)).theta(),
            ]
            for i in range(n)
        ]
    )
    th = p[rows.pose, 2]
    o = rows.offsets[rows.tag]
    tag_xy = p[rows.pose, :2] + np.column_stack(
        [np.cos(th) * o[:, 0] - np.sin(th) * o[:, 1], np.sin(th) * o[:, 0] + np.cos(th) * o[:, 1]]
    )
    dist = np.linalg.norm(tag_xy - rows.anchor_xy[rows.anchor], axis=1)
    if calibrated:
        bias = {link: values.atDouble(c_key(link)) for link in set(rows.links.tolist())}
        dist = dist + np.array([bias[link] for link in rows.links.tolist()])
    return rows.h - dist


def estimates_of(
    body: BodyTags,
    rows: BodyRows,
    values: gtsam.Values,
    covs: Covariances,
    z_m: float,
    persistence: float,
) -> list[Estimate]:
    out = []
    heading = body.heading_determined
    for i, t in enumerate(rows.times):
        pose = values.atPose2(x_key(i))
        cov = None
        if covs.poses is not None:
            cov = reported_cov(body, persistence * covs.poses[i])
        out.append(
            Estimate(
                t=float(t),
                id=body.body_id,
                xyz=vec3(np.array([pose.x(), pose.y(), z_m])),
                cov=cov,
                yaw=float(pose.theta()) if heading else None,
            )
        )
    return out


def reported_cov(body: BodyTags, pose_cov: np.ndarray) -> Mat3:
    """An estimate's 3x3 covariance from its pose's (world x, y, heading): the height's
    declared or unknown, and where the tags are at one point (the heading undetermined) the
    body's origin anywhere on the circle of their offset about them."""
    c = np.zeros((3, 3))
    c[:2, :2] = pose_cov[:2, :2]
    if not body.heading_determined:
        c[:2, :2] += np.eye(2) * float(np.sum(body.mean_offset() ** 2))
    c[2, 2] = DECLARED_VAR_M2 if body.z is not None else UNKNOWN_VAR_M2
    return mat3(c)
