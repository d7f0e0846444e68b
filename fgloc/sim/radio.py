"""The UWB radio model of the simulators: packet loss with distance (TrackIO Fig. 5), range
noise growing with distance, positive NLOS bias through walls, rare gross outliers, RSS."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Wall:
    """A vertical wall over a horizontal segment; `bias_m` is the mean NLOS excess it adds."""

    x1: float
    y1: float
    x2: float
    y2: float
    bias_m: float
    loss_db: float


@dataclass(frozen=True)
class RadioModel:
    """Parameters of one kind of UWB link (all distances in m)."""

    sigma_m: float = 0.05
    sigma_per_m: float = 0.0025
    loss50_m: float = 38.0
    loss_width_m: float = 3.0
    max_range_m: float = 42.0
    outlier_prob: float = 0.005
    outlier_max_m: float = 12.0
    wall_loss_m_per_db: float = 0.6

    def crossings(self, a: np.ndarray, b: np.ndarray, walls: tuple[Wall, ...]) -> list[Wall]:
        """The walls the straight path from `a` to `b` goes through (in plan view)."""
        return [w for w in walls if _segments_cross(a[:2], b[:2], w)]

    def success_prob(self, dist_m: float, walls: list[Wall]) -> float:
        """Chance a ranging exchange completes over `dist_m` through `walls`."""
        if dist_m > self.max_range_m:
            return 0.0
        eff = dist_m + self.wall_loss_m_per_db * sum(w.loss_db for w in walls)
        return float(1.0 / (1.0 + np.exp((eff - self.loss50_m) / self.loss_width_m)))

    def measure(self, dist_m: float, walls: list[Wall], rng: np.random.Generator) -> float:
        """One range measurement of a true distance: noise, NLOS excess, maybe an outlier."""
        noise = rng.normal(0.0, self.sigma_m + self.sigma_per_m * dist_m)
        nlos = sum(rng.exponential(w.bias_m) for w in walls)
        outlier = rng.uniform(1.0, self.outlier_max_m) if rng.random() < self.outlier_prob else 0.0
        return max(0.0, dist_m + noise + nlos + outlier)

    def rx_dbm(self, dist_m: float, walls: list[Wall], rng: np.random.Generator) -> float:
        loss = sum(w.loss_db for w in walls)
        return float(-40.0 - 20.0 * np.log10(max(dist_m, 1.0)) - loss + rng.normal(0.0, 1.5))


def _segments_cross(p: np.ndarray, q: np.ndarray, wall: Wall) -> bool:
    a, b = np.array([wall.x1, wall.y1]), np.array([wall.x2, wall.y2])

    def orient(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> float:
        return float((v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0]))

    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return (d1 * d2 < 0) and (d3 * d4 < 0)
