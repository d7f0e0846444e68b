"""Synthetic data for the tests, in one place."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from fgloc.measurements import Anchor, Range, Record
from fgloc.sim.trackio import SimOutput, TrackioScenario, simulate_trackio


@lru_cache(maxsize=8)
def simulated_testbed(seed: int = 3, duration_s: float = 40.0, **options: object) -> SimOutput:
    """The simulated TrackIO testbed. Its rounds are the fixed 6 Hz ones unless asked
    (`ranging="protocol"`, the simulator's default): the estimator tests' bounds were
    measured on them, and the protocol's rounds have tests of their own."""
    options = {"ranging": "fixed"} | options
    return simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, **options))


def anchors_square(size_m: float = 20.0, z_m: float = 0.0) -> list[Anchor]:
    corners = [(0, 0), (size_m, 0), (size_m, size_m), (0, size_m)]
    return [
        Anchor(f"a{i}", (float(x), float(y), z_m + i * 0.7)) for i, (x, y) in enumerate(corners)
    ]


def static_ranges(
    node: str,
    world_p: tuple[float, float, float],
    anchors: list[Anchor],
    times: np.ndarray,
    sigma_m: float = 0.05,
    seed: int = 0,
) -> list[Record]:
    """Ranges from a static node to every anchor at each time, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    out: list[Record] = []
    for t in times:
        for a in anchors:
            d = float(np.linalg.norm(np.subtract(world_p, a.xyz)))
            out.append(Range(float(t), node, a.id, d + rng.normal(0.0, sigma_m), sigma_m))
    return out
