"""`fgloc bench virtual --curve`: Locate3D's error against the number of virtual anchors
(§5.3, Fig. 18b) on the medium network: the edge plan measured, then solved again with k of
its nodes held by `fix` records (a camera's registered track, σ `CAMERA_SIGMA_M`, its noise
drawn), k over the curve. The nodes are the first k of one random order per seed, so each
point holds the last one's virtual anchors and more. Scored on the other nodes: a virtual
anchor's own error is its camera's."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.bench.harness import Col, table
from fgloc.core.records import CAMERA_SIGMA_M, Fix, Record
from fgloc.sim.locate3d import network_scenario
from fgloc.systems.locate3d.network import solve_network
from fgloc.systems.locate3d.plan import plan_edges

CURVE = (0, 10, 25, 50, 100)


@dataclass(frozen=True)
class CurvePoint:
    seed: int
    virtual: int
    error_m: np.ndarray  # of the nodes that are neither anchors nor virtual anchors
    determined: float  # share of those nodes
    used: int  # nodes the solver held by fixes


def virtual_curve(
    seeds: Sequence[int],
    counts: Sequence[int] = CURVE,
    scenario: str = "medium",
    profile: str = "typical",
    sigma_m: float = CAMERA_SIGMA_M,
) -> list[CurvePoint]:
    out: list[CurvePoint] = []
    for seed in seeds:
        sc = network_scenario(scenario, seed, profile)
        plan = plan_edges(sc.candidates(), sc.anchors)
        records = sc.records([(m.a, m.b) for m in plan.measures])
        rng = np.random.default_rng([seed, 18])
        others = [n for n in sc.names if n not in set(sc.anchors)]
        order = [others[k] for k in rng.permutation(len(others))]
        noise = rng.normal(0.0, sigma_m, (len(order), 3))
        for k in counts:
            held = order[:k]
            fixes: list[Record] = [
                Fix(0.0, n, _xyz(sc.where[sc.index[n]] + noise[i]), sigma_m)
                for i, n in enumerate(held)
            ]
            result = solve_network(records + fixes, covariances=False)
            scored = [e for e in result.estimates if e.id not in set(held)]
            err = np.array(
                [np.linalg.norm(np.subtract(e.xyz, sc.where[sc.index[e.id]])) for e in scored]
            )
            determined = sum(1 for e in scored if e.extra["determined"]) / max(len(scored), 1)
            used = result.counts["nodes held by fix records (virtual anchors)"]
            out.append(CurvePoint(seed, k, err, determined, used))
    return out


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


_COLUMNS = (
    Col("virtual", 8),
    Col("seeds", 6),
    Col("used", 6, ".0f"),
    Col("pos med", 9, ".3f"),
    Col("pos p90", 9, ".3f"),
    Col("determ", 8, ".1%"),
)


def format_curve(points: Sequence[CurvePoint]) -> str:
    lines = []
    for k in sorted({p.virtual for p in points}):
        group = [p for p in points if p.virtual == k]
        err = np.concatenate([p.error_m for p in group])
        lines.append(
            [
                k,
                len(group),
                np.mean([p.used for p in group]),
                float(np.median(err)),
                float(np.percentile(err, 90)),
                float(np.mean([p.determined for p in group])),
            ]
        )
    title = (
        "Locate3D medium network (1,000 nodes, 4 anchors, typical, the edge plan): 3-D error "
        f"(m) of the other nodes against the number of virtual anchors (fix records, σ "
        f"{CAMERA_SIGMA_M} m), Fig. 18b; 'used' the nodes the solver held by fixes"
    )
    return table(_COLUMNS, lines, title=[title])
