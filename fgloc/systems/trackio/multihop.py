"""Floors the sweep could not reach, through the nodes it did (TrackIO's hop2 nodes).

A node out of the UAV's reach ranges nodes inside; once those whose floor the sweep found
are tracked (horizontally by the online tracker, in height by their found floor), a node
ranging several of them on more than one floor has its height determined like any point:
TrackIO's location(-velocity) solver (`fgloc.estimator.initialize.solve_lv`, robust, 3-D,
standing still or moving by the frontend's own model choice) over `WINDOW_S` of its ranges
to them, from `SETTLE_S` after the sweep. Its height sigma gets the error it inherits from
their heights (combined as information, each node once), and the same decision as the
sweep's follows: P(floor) >= `min_prob` from the height's posterior (its covariance scaled
by the inliers' chi-square per degree of freedom, never below 1, and by their correlation
in time, as the sweep's fit), at most a quarter of the
ranges beyond 4 sigma, a mirror solution counted as half the posterior, and the fitted
height within two sigmas of the other ends' heights (beyond, it is likely a mirror across
their plane).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Range, Record
from fgloc.estimator.initialize import (
    MAX_OUTLIER_SHARE,
    OUTLIER_SIGMAS,
    Aperture,
    LvSolution,
    solve_lv,
)
from fgloc.systems.trackio.floors import FloorReport, NodeFloor, floor_probabilities
from fgloc.systems.trackio.sweepfit import correlation_factor

SETTLE_S = 5.0
WINDOW_S = 10.0
MIN_RANGES = 12
PASSES = 1  # more (nodes found in one pass as other ends in the next): harsh 10 % wrong
MAX_INDOOR_SPEED_MPS = 3.5


def multihop_floors(
    report: FloorReport,
    records: Sequence[Record],
    estimates: Sequence[Estimate],
    config: EstimatorConfig,
    min_prob: float = 0.95,
) -> FloorReport:
    """The report with the floors of undetermined nodes found through found ones, where
    their ranges in the window after the sweep determine them (`via` says "multi-hop")."""
    t0 = report.sweep_t[1] + SETTLE_S
    window = (t0, t0 + WINDOW_S)
    tracks = _tracks(estimates)
    in_window = [r for r in records if isinstance(r, Range) and window[0] <= r.t <= window[1]]
    for _ in range(PASSES):
        before = sum(v.floor is not None for v in report.nodes.values())
        report = _pass(report, in_window, tracks, config, min_prob)
        if sum(v.floor is not None for v in report.nodes.values()) == before:
            break
    return report


def _pass(
    report: FloorReport,
    ranges: list[Range],
    tracks: dict[str, np.ndarray],
    config: EstimatorConfig,
    min_prob: float,
) -> FloorReport:
    """One pass: every undetermined node from its ranges to the found nodes as they stand.
    Not the UAV's: after the sweep it flies level, and its ranges mirror a node across its
    plane (with them, harsh seeds 1-5 gave 18 % wrong floors)."""
    found = {n: v for n, v in report.nodes.items() if v.floor is not None and n in tracks}
    ends = set(found)
    rows: dict[str, list[tuple[float, str, float, float]]] = defaultdict(list)
    for r in ranges:
        for me, other in ((r.a, r.b), (r.b, r.a)):
            node = report.nodes.get(me)
            if node is not None and node.floor is None and other in ends:
                rows[me].append((r.t, other, r.range, float(r.sigma or config.range.sigma_m)))
    nodes = dict(report.nodes)
    for node_id, mine in rows.items():
        nodes[node_id] = _node_floor(nodes[node_id], mine, found, tracks, report, config, min_prob)
    return replace(report, nodes=nodes)


def _tracks(estimates: Sequence[Estimate]) -> dict[str, np.ndarray]:
    """Per node, rows of: estimate time, x, y, z, the horizontal variance (m^2) along one
    axis and the height's variance."""
    by_node: dict[str, list[Estimate]] = defaultdict(list)
    for e in estimates:
        by_node[e.id].append(e)
    out = {}
    for node_id, ests in by_node.items():
        ests.sort(key=lambda e: e.t)
        out[node_id] = np.array([(e.t, *e.xyz, *_variances(e)) for e in ests])
    return out


def _variances(e: Estimate) -> tuple[float, float]:
    if e.cov is None:
        return 1.0, 1.0
    return 0.5 * (e.cov[0][0] + e.cov[1][1]), e.cov[2][2]


def _node_floor(
    before: NodeFloor,
    rows: list[tuple[float, str, float, float]],
    found: dict[str, NodeFloor],
    tracks: dict[str, np.ndarray],
    report: FloorReport,
    config: EstimatorConfig,
    min_prob: float,
) -> NodeFloor:
    ends = {other for _, other, _, _ in rows}
    if len(rows) < MIN_RANGES or len(ends) < 3:
        return before
    t = np.array([r[0] for r in rows])
    world_c = np.zeros((len(rows), 3))
    end_var = np.zeros(len(rows))  # the other end's position variance along the range
    for i, (ti, other, _, _) in enumerate(rows):
        track = tracks[other]
        at = [float(np.interp(ti, track[:, 0], track[:, k])) for k in range(1, 6)]
        world_c[i] = at[:3]
        end_var[i] = at[3]
        if other in found:  # a found node's height is its floor's fit, not its track's
            world_c[i, 2] = float(found[other].z_m or 0.0)
        else:
            end_var[i] += at[4]
    cfg = config.range
    s = np.maximum([r[3] for r in rows], cfg.sigma_floor_m)
    sigma = np.sqrt(s**2 + cfg.extra_sigma_m**2 + end_var)
    ap = Aperture(t, world_c, np.array([r[2] for r in rows]), sigma)
    sol = _solve(ap, config)
    base = replace(before, reason=before.reason + "; through other nodes: ")
    if sol is None:
        return replace(base, reason=base.reason + "no solution fits its ranges")
    r = sol.normalized_residuals
    inlier = np.abs(r) <= OUTLIER_SIGMAS
    if np.sum(~inlier) > MAX_OUTLIER_SHARE * len(r) or np.sum(inlier) <= sol.dim + 1:
        return replace(base, reason=base.reason + f"{np.sum(~inlier)} of {len(r)} ranges off")
    # the inliers' variance factor (NLOS through slabs and walls), never below 1, and their
    # correlation in time (an NLOS episode lengthens many ranges at once), as the sweep's fit
    factor = max(1.0, float(np.sum(r[inlier] ** 2)) / float(np.sum(inlier) - sol.dim))
    factor *= correlation_factor(r, t)
    # the other ends' errors persist over the window: each node's once, not once a range
    inherited = 1.0 / sum(1.0 / _end_var(found.get(e), tracks[e]) for e in sorted(ends))
    z, sigma_z = float(sol.world_p[2]), float(np.sqrt(factor * sol.cov[2, 2] + inherited))
    probs = floor_probabilities(z, sigma_z, report.building)
    if sol.ambiguous and sol.runner_up_p is not None:
        probs = 0.5 * (
            probs + floor_probabilities(float(sol.runner_up_p[2]), sigma_z, report.building)
        )
    k = int(np.argmax(probs))
    out = NodeFloor(before.node_id, None, float(probs[k]), z, sigma_z, [float(p) for p in probs])
    out.via = "multi-hop"
    lo, hi = float(world_c[:, 2].min()), float(world_c[:, 2].max())
    if not lo - 2.0 * sigma_z <= z <= hi + 2.0 * sigma_z:
        out.reason = (
            f"through other nodes: fitted {z:.1f} +- {sigma_z:.1f} m, outside their heights "
            f"{lo:.1f}-{hi:.1f} m (a mirror across them cannot be ruled out)"
        )
    elif probs[k] < min_prob:
        out.reason = f"through other nodes: floor {k + 1} only at P = {probs[k]:.2f}"
    else:
        out.floor = k
    return out


def _end_var(node: NodeFloor | None, track: np.ndarray) -> float:
    """An other end's height variance (its floor's fit, or its track's: the UAV) and
    horizontal variance, typical over the window."""
    var_z = (node.sigma_z_m or 1.0) ** 2 if node is not None else float(np.median(track[:, 5]))
    return float(var_z + np.median(track[:, 4]))


def _solve(ap: Aperture, config: EstimatorConfig) -> LvSolution | None:
    """Standing still, or moving where that fits clearly better (the frontend's choice)."""
    t_mid = float(0.5 * (ap.t_s.min() + ap.t_s.max()))
    still = solve_lv(ap, t_mid, static=True)
    moving = solve_lv(
        ap,
        t_mid,
        guess_p=still.world_p if still is not None else None,
        vel_sigma_mps=config.init.vel_sigma_mps / 2,
        max_speed_mps=MAX_INDOOR_SPEED_MPS,
        multi_start=still is None,
    )
    if still is None or (
        moving is not None and still.cost - moving.cost > config.init.moving_delta_cost
    ):
        return moving
    return still
