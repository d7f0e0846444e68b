"""`fgloc bench locate3d --scenario free`: a network without anchors over time (fgloc issue
27). The small room with no anchor, some of its nodes walking, solved epoch by epoch, with
its frame held (`fgloc.systems.locate3d.frames`) and without (each epoch in the frame its
gauge gives). Scored two ways against the truth: each epoch moved onto the truth by its own
rigid fit (the shape, what an epoch alone can be right about), and every epoch by one rigid
fit over all of them (the tracks, what a user of one frame sees). The target: the tracks
within 1.5 times the shape's error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgloc.bench.harness import Col, table
from fgloc.eval.align import fit_rigid
from fgloc.sim.locate3d import small_scenario
from fgloc.systems.locate3d.network import solve_epochs

FREE_EPOCHS = 60
FREE_WALKERS = (3, 6)
FREE_METHODS = ("held", "unheld")
TUNED_ON = "seeds 1-16: typical 1-5 (4-5 over 300 epochs), 6 walkers 7-9, every profile 10-16"
TARGET_RATIO = 1.5


@dataclass
class FrameRow:
    profile: str
    walkers: int
    method: str
    seed: int
    shape_m: np.ndarray  # each epoch aligned alone
    tracks_m: np.ndarray  # every epoch by one fit


def frames_bench(
    seeds: Sequence[int],
    profiles: Sequence[str] = ("typical",),
    walkers: Sequence[int] = FREE_WALKERS,
    epochs: int = FREE_EPOCHS,
) -> list[FrameRow]:
    rows = []
    for profile in profiles:
        for count in walkers:
            for seed in seeds:
                sim = small_scenario(seed, 10, 0, profile, epochs, count)
                truth = {(tr.t, tr.id): np.array(tr.xyz) for tr in sim.truth}
                for method in FREE_METHODS:
                    results = solve_epochs(sim.records, hold_frames=method == "held")
                    est = [np.array([e.xyz for e in r.estimates]) for r in results]
                    true = [np.array([truth[(e.t, e.id)] for e in r.estimates]) for r in results]
                    shape = np.concatenate([_aligned(e, t) for e, t in zip(est, true, strict=True)])
                    tracks = _aligned(np.concatenate(est), np.concatenate(true))
                    rows.append(FrameRow(profile, count, method, seed, shape, tracks))
    return rows


def _aligned(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    R, t = fit_rigid(est, truth)
    return np.linalg.norm(est @ R.T + t - truth, axis=1)


_COLUMNS = (
    Col("profile", 9, align="<"),
    Col("method", 8, align="<"),
    Col("walkers", 8),
    Col("seeds", 6),
    Col("shape med", 10, ".3f"),
    Col("tracks med", 11, ".3f"),
    Col("tracks p90", 11, ".3f"),
    Col("ratio", 7, ".2f"),
    Col("worst seed", 11, ".2f"),
)


def format_frames(rows: list[FrameRow]) -> str:
    keys = sorted({(r.profile, r.method, r.walkers) for r in rows})
    lines = []
    for key in keys:
        group = [r for r in rows if (r.profile, r.method, r.walkers) == key]
        shape = np.concatenate([r.shape_m for r in group])
        tracks = np.concatenate([r.tracks_m for r in group])
        worst = max(np.median(r.tracks_m) / np.median(r.shape_m) for r in group)
        ratio = np.median(tracks) / np.median(shape)
        lines.append(
            [
                *key,
                len(group),
                np.median(shape),
                np.median(tracks),
                np.percentile(tracks, 90),
                ratio,
                worst,
            ]
        )
    title = (
        f"A network without anchors over {FREE_EPOCHS} epochs (the room, 10 nodes): 3-D error "
        "(m) of each epoch aligned alone (shape) and of every epoch by one rigid fit "
        f"(tracks); ratio tracks/shape, target <= {TARGET_RATIO} [tuned on {TUNED_ON}]"
    )
    return table(_COLUMNS, lines, title=[title])
