"""Rigid bodies online: each body a chain of `Pose2` states in a fixed-lag iSAM2 window, with
its range biases in the same graph, one update per round.

The model is the smoother's (`bodies.py`): one pose per `body.step_s` of the body's ranges,
a random walk between poses, native `RangeFactorWithTransformBias2D` factors through each
tag's offset, and (with `body.calibrate`) a bias per anchor, per tag and per link with the
hardware's priors. Online the sigmas are the declared ones: the smoother fits their scales
from the whole log, and a window of `online.lag_s` is too short to. The anchors and the
biases are stamped anew every round, so they stay in the window while poses older than
`online.lag_s` are marginalised (their information kept as a prior on what remains).

A body starts once one of its poses has two tags multilaterated (the smoother's start, on
the ranges so far), its first pose held by a wide prior there. After a silence longer than
half the window its graph starts afresh the same way, each bias carried into it as a prior
of its last estimate and marginal sigma (the biases' correlations are not carried).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Anchor, Body, Estimate, Range, Record, vec3
from fgloc.core.results import NodeStatus
from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.backend import FixedLagBackend
from fgloc.estimator.bodies import HEADING_NOTE, BodyTags, bodies_of, body_claim, rows_of
from fgloc.estimator.bodygraph import (
    a_key,
    c_key,
    l_key,
    start_poses,
    t_key,
    tie_factor,
    x_key,
)
from fgloc.estimator.bodyresults import reported_cov
from fgloc.estimator.delta import GraphDelta

NEVER = 1e9  # linear unknowns (anchors, biases) are never relinearised
MAX_PENDING = 4096  # ranges a body keeps while it waits to start (the oldest go first)
MAX_ANCHORS = 64  # a link's key is tag * MAX_ANCHORS + anchor
WIDE_START = np.array([1.0, 1.0, math.pi])  # the first pose's prior sigmas (m, m, rad)


@dataclass
class _Live:
    """One body's online state."""

    tags: BodyTags
    backend: FixedLagBackend
    anchors: list[str] = field(default_factory=list)  # each one's index in the keys, for good
    placed: set[int] = field(default_factory=set)  # anchors in this graph
    n_poses: int = 0
    pose_t: float = -math.inf  # the newest pose's first range's time
    last: gtsam.Pose2 | None = None
    last_cov: np.ndarray | None = None
    pending: list[Range] = field(default_factory=list)  # before the start
    links: set[int] = field(default_factory=set)  # in this graph
    biases: dict[int, float] = field(default_factory=dict)  # key -> last estimate
    carried: dict[int, float] = field(default_factory=dict)  # key -> sigma, into a new graph
    fresh: bool = True  # the next pose starts a graph

    @property
    def tag_order(self) -> list[str]:
        return sorted(self.tags.offsets)


def _backend(config: EstimatorConfig) -> FixedLagBackend:
    """A fixed-lag window of one body's graph: poses relinearised past the configured
    threshold (metres and, for the heading, radians), the rest never."""
    cfg = config.online
    step = cfg.relinearize_threshold
    chars = {"x": np.full(3, step), "l": np.full(2, NEVER)}
    chars |= {c: np.full(1, NEVER) for c in ("a", "t", "c")}
    return FixedLagBackend(
        cfg.lag_s, cfg.marginalize_every_s, step, cfg.relinearize_skip, thresholds=chars
    )


class BodyTracker:
    """Every body of the log, tracked online. `take` keeps what is a body's (its `body`
    records and its tags' ranges) and returns the other records; `update` adds the round and
    returns each body's newest pose."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.anchors: dict[str, np.ndarray] = {}
        self.counts: Counter[str] = Counter()
        self._declared: list[Body] = []
        self._live: dict[str, _Live] = {}
        self._tag_body: dict[str, str] = {}
        self._round: dict[str, list[Range]] = {}

    def take(self, records: Sequence[Record]) -> list[Record]:
        """The records that are not a body's (anchors are kept and passed on)."""
        if not self._declared and not any(isinstance(r, Body) for r in records):
            return list(records)  # no body declared: nothing here
        out: list[Record] = []
        declared = False
        for r in records:
            if isinstance(r, Body):
                self._declared.append(r)
                declared = True
                continue
            if isinstance(r, Anchor):
                self.anchors.setdefault(r.id, np.asarray(r.xyz, float))
            out.append(r)
        if declared:
            self._declare()
        rest: list[Record] = []
        for r in out:
            claim = body_claim(r, self._tag_body, self._live)
            if claim is None:
                rest.append(r)
            elif claim.startswith("unused:"):
                self.counts[claim] += 1
            else:
                self._round.setdefault(claim, []).append(r)  # type: ignore[arg-type]
        return rest

    def _declare(self) -> None:
        for body_id, tags in bodies_of(self._declared, Counter(), frozenset(self.anchors)).items():
            live = self._live.get(body_id)
            if live is None:
                self._live[body_id] = _Live(tags, _backend(self.config))
            elif live.last is None:
                live.tags = tags  # tags declared later join before the start, not after
        self._tag_body = {t: b for b, live in self._live.items() for t in live.tags.offsets}
        self.counts["used: body record"] = len(self._declared)

    def update(self) -> list[Estimate]:
        """The round's ranges into each body's graph; each updated body's newest pose."""
        out = []
        for body_id in sorted(self._round):
            live = self._live[body_id]
            ranges = sorted(self._round[body_id], key=lambda r: r.t)
            gap = 0.5 * self.config.online.lag_s
            if live.last is not None and elapsed_reaches(live.pose_t, ranges[0].t, gap):
                self._afresh(live)
            if live.last is None:
                live.pending = (live.pending + ranges)[-MAX_PENDING:]
                estimate = self._start(live)
            else:
                estimate = self._add(live, ranges)
            if estimate is not None:
                out.append(estimate)
        self._round = {}
        return out

    def _start(self, live: _Live) -> Estimate | None:
        rows, _ = rows_of(live.tags, live.pending, self.anchors, self.config, Counter())
        if rows is None:
            return None
        started: Counter[str] = Counter()
        poses = start_poses(rows, started)
        if started["start: poses without two multilaterated tags"] == len(rows.times):
            return None  # no pose yet has two tags
        live.last, pending, live.pending = poses[0], live.pending, []
        return self._add(live, pending)

    def _add(self, live: _Live, ranges: list[Range]) -> Estimate | None:
        """The round's ranges as poses and factors, then one solver update."""
        cfg, body = self.config, self.config.body
        rows, z_m = rows_of(live.tags, ranges, self.anchors, cfg, self.counts)
        if rows is None:
            return None
        delta = GraphDelta()
        newest_t = float(rows.t[-1])
        for a in rows.anchors:
            if a not in live.anchors and len(live.anchors) < MAX_ANCHORS:
                live.anchors.append(a)  # its index stays its own: the links' keys use it
            j = live.anchors.index(a) if a in live.anchors else -1
            if j >= 0 and j not in live.placed:
                live.placed.add(j)
                xy = np.asarray(self.anchors[a][:2], float)
                delta.values.insert(l_key(j), xy)
                exact = gtsam.noiseModel.Isotropic.Sigma(2, cfg.anchor.exact_sigma_m)
                delta.factors.add(gtsam.PriorFactorPoint2(l_key(j), xy, exact))
        index = {a: j for j, a in enumerate(live.anchors)}
        huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.range.kernel_k)
        order = live.tag_order
        for t, k, j_rows, h, sigma_m in zip(
            rows.t.tolist(),
            rows.tag.tolist(),
            rows.anchor.tolist(),
            rows.h.tolist(),
            rows.sigma.tolist(),
            strict=True,
        ):
            if live.n_poses == 0 or live.fresh or elapsed_reaches(live.pose_t, t, body.step_s):
                self._new_pose(live, t, delta)
            found = index.get(rows.anchors[j_rows])
            if found is None:
                self.counts[f"unused: range to a body's anchor beyond the first {MAX_ANCHORS}"] += 1
                continue
            j, tag = found, rows.tags[k]
            k_all = order.index(tag)
            o = live.tags.offsets[tag]
            white = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
            noise = gtsam.noiseModel.Robust.Create(huber, white)
            offset = gtsam.Pose2(float(o[0]), float(o[1]), 0.0)
            x = x_key(live.n_poses - 1)
            factor: gtsam.NonlinearFactor
            if body.calibrate:
                link = k_all * MAX_ANCHORS + j
                self._calibration(live, link, delta)
                factor = gtsam.RangeFactorWithTransformBias2D(
                    x, l_key(j), c_key(link), h, noise, offset
                )
            else:
                factor = gtsam.RangeFactorWithTransform2D(x, l_key(j), h, noise, offset)
            delta.factors.add(factor)
            self.counts["used: range (rigid body, online)"] += 1
        for j in sorted(live.placed):  # the anchors and biases stay in the window
            delta.stamps[l_key(j)] = newest_t
        for key in self._bias_keys(live):
            delta.stamps[key] = newest_t
        live.backend.update(delta)
        values = live.backend.estimate()
        newest = x_key(live.n_poses - 1)
        live.last = values.atPose2(newest)
        live.biases = {key: values.atDouble(key) for key in self._bias_keys(live)}
        live.last_cov = live.backend.covariances([newest]).get(newest, live.last_cov)
        return self._estimate(live, z_m)

    def _afresh(self, live: _Live) -> None:
        """A new graph after a silence: the body starts again from its ranges (as at the
        first), the biases from their last estimates under their priors."""
        self.counts["body graph started afresh after a silence"] += 1
        keys = self._bias_keys(live)
        covs = live.backend.covariances(keys)
        live.carried = {k: float(np.sqrt(c[0, 0])) for k, c in covs.items() if c[0, 0] > 0}
        live.backend = _backend(self.config)
        live.placed, live.links, live.fresh, live.last = set(), set(), True, None

    def _new_pose(self, live: _Live, t: float, delta: GraphDelta) -> None:
        body = self.config.body
        key = x_key(live.n_poses)
        assert live.last is not None
        delta.values.insert(key, live.last)
        delta.stamps[key] = t
        walk = np.array([body.q_xy, body.q_xy, body.q_yaw])
        if live.fresh:  # the last pose, loosened over the gap (wide at the very start)
            dt = t - live.pose_t if math.isfinite(live.pose_t) else math.inf
            sig = (
                WIDE_START
                if not math.isfinite(dt)
                else np.minimum(walk * math.sqrt(dt), WIDE_START)
            )
            noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
            delta.factors.add(gtsam.PriorFactorPose2(key, live.last, noise))
            live.fresh = False
        else:
            noise = gtsam.noiseModel.Diagonal.Sigmas(walk * math.sqrt(max(t - live.pose_t, 1e-3)))
            previous = x_key(live.n_poses - 1)
            delta.factors.add(gtsam.BetweenFactorPose2(previous, key, gtsam.Pose2(), noise))
        live.n_poses += 1
        live.pose_t = t

    def _calibration(self, live: _Live, link: int, delta: GraphDelta) -> None:
        """A link's bias, tied to its anchor's and its tag's (each added with its prior the
        first time), the first time the link is ranged in this graph."""
        if link in live.links:
            return
        body = self.config.body
        k, j = divmod(link, MAX_ANCHORS)
        prior = gtsam.noiseModel.Isotropic.Sigma(1, body.bias_sigma_m)
        seen = [divmod(x, MAX_ANCHORS) for x in live.links]
        for key, new in (
            (a_key(j), j not in {b for _, b in seen}),
            (t_key(k), k not in {a for a, _ in seen}),
        ):
            if new:
                self._bias_prior(live, key, delta, prior)
        self._bias_prior(live, c_key(link), delta, None)
        tie = gtsam.noiseModel.Isotropic.Sigma(1, body.link_sigma_m)
        delta.factors.add(tie_factor(c_key(link), a_key(j), t_key(k), tie))
        live.links.add(link)

    @staticmethod
    def _bias_prior(
        live: _Live, key: int, delta: GraphDelta, prior: gtsam.noiseModel.Base | None
    ) -> None:
        """A bias into the graph: with the prior carried from the last graph where there was
        one, else with `prior` (none for a link's own: its tie holds it)."""
        start = live.biases.get(key, 0.0)
        delta.values.insert(key, start)
        if key in live.carried:
            sigma = gtsam.noiseModel.Isotropic.Sigma(1, live.carried[key])
            delta.factors.add(gtsam.PriorFactorDouble(key, start, sigma))
        elif prior is not None:
            delta.factors.add(gtsam.PriorFactorDouble(key, 0.0, prior))

    @staticmethod
    def _bias_keys(live: _Live) -> list[int]:
        keys: set[int] = set()
        for link in live.links:
            k, j = divmod(link, MAX_ANCHORS)
            keys |= {c_key(link), a_key(j), t_key(k)}
        return sorted(keys)

    def _estimate(self, live: _Live, z_m: float) -> Estimate:
        pose = live.last
        assert pose is not None
        cov = None
        if live.last_cov is not None:
            rot = np.eye(3)
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            rot[:2, :2] = [[c, -s], [s, c]]  # Pose2 marginals are in the body frame
            cov = reported_cov(live.tags, rot @ live.last_cov @ rot.T)
        xyz = vec3(np.array([pose.x(), pose.y(), z_m]))
        yaw = float(pose.theta()) if live.tags.heading_determined else None
        return Estimate(live.pose_t, live.tags.body_id, xyz, cov, yaw=yaw)

    def status(self) -> list[NodeStatus]:
        out = []
        for body_id, live in sorted(self._live.items()):
            if live.last is None:
                reason = "not started: no pose yet with two tags multilaterated"
                out.append(NodeStatus(body_id, "pending", reason))
                continue
            st = NodeStatus(body_id, "tracking", "tracked as a rigid body (its tags' ranges)")
            st.last_t = live.pose_t
            if not live.tags.heading_determined:
                st.checks["heading"] = {"found": HEADING_NOTE}
            if self.config.body.calibrate:
                order = live.tag_order
                st.calibration["range_bias"] = {
                    "links": {
                        f"{order[link // MAX_ANCHORS]}-{live.anchors[link % MAX_ANCHORS]}": round(
                            live.biases.get(c_key(link), 0.0), 4
                        )
                        for link in sorted(live.links)
                    }
                }
            out.append(st)
        return out
