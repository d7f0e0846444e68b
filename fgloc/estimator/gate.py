"""The innovation gate: a measurement between tracked ends is weighed (Huber) on its
innovation against the ends' predictions, whose own uncertainty (the last marginal plus the
motion noise since) widens it; one beyond a chi-square bound is not the node's and is
dropped. What an innovation says of a change of motion goes to the plug-ins."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from factors import huber_weight
from factors.registry import MeasurementModel
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Range, Record, Tdoa
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.policy import Plugin, RangeInnovation

PREDICTION_SIGMA_M = 0.3  # least uncertainty of a predicted position, for robust weights
GATE_CHI2_1DOF = 23.9  # chi-square, 1 dof, p = 1e-6: a range this unlikely is not the node's


class InnovationGate:
    def __init__(
        self,
        config: EstimatorConfig,
        builder: GraphBuilder,
        uncertainty: Callable[[str], float],
        last_measured: dict[str, float],
        counts: Counter[str],
        plugins: list[Plugin],
    ) -> None:
        """`uncertainty(node)`: a tracked node's position sigma (m); `last_measured`,
        `counts` and `plugins` are the frontend's (shared)."""
        self.config, self.builder, self.uncertainty = config, builder, uncertainty
        self.last_measured, self.counts, self.plugins = last_measured, counts, plugins

    def range(self, rec: Range, sigma: float) -> tuple[float | None, float, float, float]:
        """A range between tracked nodes: its weight (None: gated), innovation, the
        innovation's sigma and its link's predicted persistent excess (0 unless estimated,
        `fgloc.estimator.linkexcess`), which the innovation is taken net of; the plug-ins see
        each end's prediction (`Plugin.range_innovation`)."""
        world_p = {n: self.builder.predict(n, rec.t) for n in (rec.a, rec.b)}
        var_h = {n: self.prediction_var(n, rec.t) for n in (rec.a, rec.b)}
        offset, offset_var = (0.0, 0.0)
        if self.builder.excess is not None:
            offset, offset_var = self.builder.excess.predict(rec.a, rec.b, rec.t)
        distance = float(np.linalg.norm(world_p[rec.a] - world_p[rec.b]))
        innovation = rec.range - offset - distance
        sigma_innovation = float(np.sqrt(sigma**2 + offset_var + var_h[rec.a] + var_h[rec.b]))
        weight = self.weight("range", innovation, sigma, sigma_innovation, rec.t, (rec.a, rec.b))
        if weight is not None and self.builder.nlos is not None:
            weight = self.builder.nlos.observe(rec.a, rec.b, rec.t, innovation, sigma_innovation)
        seen = RangeInnovation(rec, sigma, world_p, var_h, innovation, sigma_innovation)
        for plugin in self.plugins:
            plugin.range_innovation(seen)
        return weight, innovation, sigma_innovation, offset

    def tdoa_weight(self, rec: Tdoa, sigma: float) -> float | None:
        """A TDoA's Huber weight from its innovation against its ends' predicted positions
        (the gradient carries their uncertainty into the TDoA), as a range's; None, and
        counted, when it fails the innovation chi-square test (a misdetected first path)."""
        p_tag, p_a, p_b = (self.builder.predict(n, rec.t) for n in (rec.tag, rec.a, rec.b))
        to_a, to_b = p_a - p_tag, p_b - p_tag
        dist_a, dist_b = (
            max(float(np.linalg.norm(to_a)), 1e-6),
            max(float(np.linalg.norm(to_b)), 1e-6),
        )
        innovation = rec.tdoa - (dist_b - dist_a)
        grad_tag, grad_a, grad_b = to_a / dist_a - to_b / dist_b, to_a / dist_a, to_b / dist_b
        sigma_innovation = float(
            np.sqrt(
                sigma**2
                + float(grad_tag[:2] @ grad_tag[:2]) * self.prediction_var(rec.tag, rec.t)
                + float(grad_a[:2] @ grad_a[:2]) * self.prediction_var(rec.a, rec.t)
                + float(grad_b[:2] @ grad_b[:2]) * self.prediction_var(rec.b, rec.t)
            )
        )
        weight = self.weight("tdoa", innovation, sigma, sigma_innovation, rec.t, (rec.tag,))
        for plugin in self.plugins:
            plugin.tdoa_innovation(rec, innovation, sigma, weight is not None)
        return weight

    def weight(
        self,
        kind: str,
        innovation: float,
        sigma: float,
        sigma_innovation: float,
        t: float,
        movers: tuple[str, ...],
    ) -> float | None:
        """A measurement's Huber weight on its innovation, or None (counted) when it fails
        the innovation chi-square test; what the innovation says of a turn goes to the
        tracked `movers`."""
        if innovation**2 > GATE_CHI2_1DOF * sigma_innovation**2:
            self.counts[f"dropped: {kind} failing the innovation chi-square test"] += 1
            return None
        # what the prediction's own uncertainty explains is not evidence of a turn
        steady = float(np.hypot(sigma, PREDICTION_SIGMA_M))
        turn_evidence = innovation * min(1.0, steady / sigma_innovation)
        for plugin in self.plugins:
            plugin.innovation(t, movers, turn_evidence)
        return huber_weight(innovation, sigma_innovation, self.config.range.kernel_k)

    def prediction_var(self, node_id: str, t: float) -> float:
        """Variance (m^2, per horizontal axis) of a node's predicted position at `t`: its last
        marginal plus the motion noise since it was last measured (white-noise acceleration:
        q dt^3 / 3 on position, and the velocity's own growth q dt carried over dt)."""
        if node_id in self.builder.anchors:
            return 0.0
        if node_id not in self.builder.chains:
            return max(self.builder.externals.var_h(node_id, t), PREDICTION_SIGMA_M**2)
        sigma_h = self.uncertainty(node_id)
        base = max(0.5 * sigma_h**2, PREDICTION_SIGMA_M**2)
        dt = max(t - self.last_measured.get(node_id, t), 0.0)
        chain = self.builder.chains[node_id]
        q_xy = float(chain.motion.q(float(np.linalg.norm(chain.newest.v[:2])), False)[0])
        return base + q_xy * dt**3 / 3.0 + q_xy * dt * dt**2

    def record_sigma(self, model: MeasurementModel, record: Record) -> float:
        """A record's sigma (or its model's default); a TDoA is of UWB arrivals as a range
        is, so it gets the range's floor and, in quadrature, its NLOS and multipath term."""
        sigma = float(getattr(record, "sigma", None) or model.default_sigma)
        if isinstance(record, Tdoa):
            return self.config.range.sigma_of(sigma)
        return sigma
