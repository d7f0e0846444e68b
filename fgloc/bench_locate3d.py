"""`fgloc bench locate3d`: the small room (`fgloc.sim.locate3d.small_scenario`) per seed,
solved from no prior layout: position error, heading and whole-orientation error, links
measured (with angles and range only) and the wall time of the solve. (The medium and city
scenarios, the range-only baseline and edge planning are still to come.)"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from fgloc.locate3d.network import solve_network
from fgloc.sim.locate3d import small_scenario


@dataclass
class Locate3dRow:
    seed: int
    position_m: np.ndarray
    heading_deg: np.ndarray
    orientation_deg: np.ndarray
    with_angles: int
    range_only: int
    solve_s: float


def locate3d_bench(seeds: Sequence[int]) -> list[Locate3dRow]:
    rows = []
    for seed in seeds:
        sim = small_scenario(seed)
        start = time.perf_counter()
        result = solve_network(sim.records)
        wall = time.perf_counter() - start
        position, heading, whole = [], [], []
        for est in result.estimates:
            truth = sim.poses[est.id]
            position.append(float(np.linalg.norm(np.subtract(est.xyz, truth.translation()))))
            solved = result.poses[est.id].rotation()
            heading.append(
                abs(float(np.angle(np.exp(1j * (solved.yaw() - truth.rotation().yaw())))))
            )
            whole.append(float(np.linalg.norm(gtsam.Rot3.Logmap(truth.rotation().between(solved)))))
        counts = result.counts
        range_only = sum(v for k, v in counts.items() if k.startswith("peer:"))
        rows.append(
            Locate3dRow(
                seed,
                np.array(position),
                np.rad2deg(heading),
                np.rad2deg(whole),
                counts["peer factors"] - range_only,
                range_only,
                wall,
            )
        )
    return rows


def format_locate3d(rows: list[Locate3dRow]) -> str:
    head = (
        f"{'seed':>5}{'pos med':>9}{'pos max':>9}{'head med':>10}{'head max':>10}"
        f"{'orient med':>12}{'angles':>8}{'range':>7}{'solve s':>9}"
    )
    out = [
        "small room, 10 nodes (3 anchors), from no prior layout: position (m), heading and "
        "whole orientation (deg), links with angles / range only",
        head,
        "-" * len(head),
    ]
    for r in rows:
        out.append(
            f"{r.seed:>5}{np.median(r.position_m):>9.3f}{r.position_m.max():>9.3f}"
            f"{np.median(r.heading_deg):>10.2f}{r.heading_deg.max():>10.2f}"
            f"{np.median(r.orientation_deg):>12.2f}{r.with_angles:>8}{r.range_only:>7}"
            f"{r.solve_s:>9.3f}"
        )
    pos = np.concatenate([r.position_m for r in rows])
    hd = np.concatenate([r.heading_deg for r in rows])
    whole = np.concatenate([r.orientation_deg for r in rows])
    out.append(
        f"{'all':>5}{np.median(pos):>9.3f}{pos.max():>9.3f}{np.median(hd):>10.2f}"
        f"{hd.max():>10.2f}{np.median(whole):>12.2f}"
    )
    return "\n".join(out)
