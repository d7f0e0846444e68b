"""The radio model of the simulators: UWB packet loss with distance (TrackIO Fig. 5), range
noise growing with distance, NLOS excess through walls in episodes, rare gross outliers, RSS,
and the wandering error of a GPS.

How noisy the radio is comes from a named `RadioProfile` (`clean`, `typical`, `harsh`), so an
estimator tuned on one profile can be reported on the others. `typical` is what the
simulator did before profiles existed, except that NLOS excess now comes in episodes on a
share of wall crossings instead of as white noise on every one (see `PROFILES`).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator

from fgloc.core.errors import ConfigError
from fgloc.world.noise import FAMILIES, apply_family, split_name

RADIO_NAMES: tuple[str, ...] = ("clean", "typical", "harsh")


def _check_radio_name(name: str) -> str:
    try:
        radio_profile(name)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None  # pydantic reports it as a ValidationError
    return name


# a profile's name, or PROFILE+FAMILY[@STRENGTH] (fgloc.world.noise), checked on validation
RadioName = Annotated[str, AfterValidator(_check_radio_name)]


@dataclass(frozen=True)
class Wall:
    """A vertical wall over a horizontal segment. `bias_m` is the mean excess an NLOS crossing
    of it adds at `nlos_scale` 1; `loss_db` is what it takes off the link budget."""

    x1: float
    y1: float
    x2: float
    y2: float
    bias_m: float
    loss_db: float


@dataclass(frozen=True)
class RadioProfile:
    """How noisy the radio is. Distances in m, times in s, probabilities in [0, 1].

    Ranges: `true + noise + NLOS + outlier`, never below 0.
    - noise: Gaussian, σ = `sigma_base_m + sigma_per_m · d`; a record's `sigma` is the nominal
      `sigma_m` (what a device reports), which the actual σ equals at d = 20 m.
    - NLOS: each wall a link crosses is, for an episode, either clear or NLOS (with
      probability `nlos_share`); an NLOS wall adds a fixed excess for the whole episode, drawn
      from an exponential of mean `nlos_scale · wall.bias_m` truncated at `nlos_max_m`.
      Episodes of a (link, wall) last an exponential time of mean `nlos_coherence_s`; with
      `nlos_coherence_s` 0 every range draws its own (a mixture, independent per range).
      `nlos_mode` uniform draws the excess uniformly in `nlos_min_m`..`nlos_max_m` instead.
    - multipath: with probability `multipath_prob` a range is shortened by an exponential of
      mean `multipath_mean_m`, at most `multipath_max_m` (an early path).
    - outliers: with probability `outlier_prob` (the simulator halves it on the UAV's links to
      the ground beacons) a range is `outlier_min_m`..`outlier_max_m` too long (uniform).
    GPS fixes: true position + a first-order Gauss-Markov bias (time constant `gps_tau_s`,
    standard deviation 0.75, 0.75, 1.0 × `gps_bias_m` in x, y, z) + white noise of
    `gps_white_m` per axis; a fix's `sigma` is `gps_bias_m`. With `gps_walk_m_sqrt_s` > 0 the
    bias is a random walk instead; `gps_bias_scale` scales the actual bias, not the declared.
    The families of `fgloc.world.noise` set the fields after `outlier_min_m`.
    """

    name: str
    sigma_m: float
    sigma_base_m: float
    sigma_per_m: float
    nlos_share: float
    nlos_scale: float
    nlos_coherence_s: float
    outlier_prob: float
    outlier_max_m: float
    gps_bias_m: float
    gps_tau_s: float
    gps_white_m: float
    nlos_max_m: float = 1.5
    outlier_min_m: float = 1.0
    # the shapes of `fgloc.world.noise`'s families; the defaults are the profiles' own
    nlos_mode: Literal["exponential", "uniform"] = "exponential"  # uniform: nlos_min..max_m
    nlos_min_m: float = 0.0
    multipath_prob: float = 0.0  # a range shortened by an exponential of multipath_mean_m
    multipath_mean_m: float = 0.0
    multipath_max_m: float = 0.6
    gps_walk_m_sqrt_s: float = 0.0  # > 0: the GPS bias a random walk instead
    gps_bias_scale: float = 1.0  # the actual GPS bias over the declared `gps_bias_m`
    declared_sigma_scale: float = 1.0  # a range record's sigma over the nominal `sigma_m`

    @property
    def declared_sigma_m(self) -> float:
        """The σ a range record declares (what a device reports)."""
        return self.sigma_m * self.declared_sigma_scale

    def sigma_at(self, dist_m: float) -> float:
        """The actual standard deviation of the white range noise at `dist_m`."""
        return self.sigma_base_m + self.sigma_per_m * dist_m

    def scaled(self, range_sigma_m: float) -> RadioProfile:
        """The same profile with its range noise scaled to the nominal `range_sigma_m`."""
        k = range_sigma_m / self.sigma_m
        return dataclasses.replace(
            self,
            sigma_m=range_sigma_m,
            sigma_base_m=k * self.sigma_base_m,
            sigma_per_m=k * self.sigma_per_m,
        )


PROFILES: dict[str, RadioProfile] = {
    # a good day: short NLOS episodes on one wall crossing in five, a 1 m GPS bias
    "clean": RadioProfile(
        name="clean",
        sigma_m=0.05,
        sigma_base_m=0.025,
        sigma_per_m=0.00125,
        nlos_share=0.2,
        nlos_scale=1.0,
        nlos_coherence_s=0.5,
        outlier_prob=0.005,
        outlier_max_m=5.0,
        gps_bias_m=1.0,
        gps_tau_s=120.0,
        gps_white_m=0.2,
    ),
    # the defaults before profiles: σ 0.05 + 0.0025/m (0.10 m nominal); the same mean excess
    # per wall crossing, 0.15 m exterior and 0.06 m interior (0.4 x 2.5 x bias_m), but now in
    # 1 s episodes; 0.5 % outliers up to 12 m; GPS bias 2.5 m wandering over 60 s
    "typical": RadioProfile(
        name="typical",
        sigma_m=0.10,
        sigma_base_m=0.05,
        sigma_per_m=0.0025,
        nlos_share=0.4,
        nlos_scale=2.5,
        nlos_coherence_s=1.0,
        outlier_prob=0.005,
        outlier_max_m=12.0,
        gps_bias_m=2.5,
        gps_tau_s=60.0,
        gps_white_m=0.3,
    ),
    # NLOS on most crossings for seconds at a time (mean 0.75 m exterior before truncation),
    # 3 % outliers up to 20 m, a 3 m GPS bias that wanders within 30 s
    "harsh": RadioProfile(
        name="harsh",
        sigma_m=0.20,
        sigma_base_m=0.10,
        sigma_per_m=0.005,
        nlos_share=0.6,
        nlos_scale=5.0,
        nlos_coherence_s=3.0,
        outlier_prob=0.03,
        outlier_max_m=20.0,
        gps_bias_m=3.0,
        gps_tau_s=30.0,
        gps_white_m=0.5,
    ),
}


def radio_profile(name: str) -> RadioProfile:
    """The named profile, or `PROFILE+FAMILY[@STRENGTH]` (`fgloc.world.noise`); a
    `ConfigError` naming the choices for an unknown name."""
    base, family, strength = split_name(name)
    if base not in PROFILES:
        raise ConfigError(f"unknown radio profile '{base}': use one of {', '.join(PROFILES)}")
    if family is None:
        return PROFILES[base]
    return apply_family(PROFILES[base], family, strength)


def radio_names(spec: str) -> list[str]:
    """Profile names from `all`, one name, or a comma-separated list; `families` (or
    `PROFILE+families[@S]`) is every noise family on `typical` (on PROFILE, at S)."""
    names: list[str] = []
    for item in [*PROFILES] if spec == "all" else [s.strip() for s in spec.split(",")]:
        base, _, rest = item.partition("+")
        fam, at, strength = rest.partition("@")
        if item == "families" or fam == "families":
            suffix = f"@{strength}" if at else ""
            names += [f"{base if fam else 'typical'}+{f}{suffix}" for f in FAMILIES]
        elif item:
            names.append(item)
    for name in names:
        radio_profile(name)
    return names


@dataclass(frozen=True)
class RadioModel:
    """Link budget of one kind of UWB link: packet loss and RSS (all distances in m)."""

    loss50_m: float = 38.0
    loss_width_m: float = 3.0
    max_range_m: float = 42.0
    wall_loss_m_per_db: float = 0.6

    def crossings(self, a: np.ndarray, b: np.ndarray, walls: tuple[Wall, ...]) -> list[Wall]:
        """The walls the straight path from `a` to `b` goes through (in plan view)."""
        if not walls:
            return []
        return [walls[i] for i in np.flatnonzero(crossed_walls(a, b, walls)[0])]

    def success_prob(self, dist_m: float, walls: list[Wall]) -> float:
        """Chance a ranging exchange completes over `dist_m` through `walls`."""
        if dist_m > self.max_range_m:
            return 0.0
        eff = dist_m + self.wall_loss_m_per_db * sum(w.loss_db for w in walls)
        return float(1.0 / (1.0 + np.exp((eff - self.loss50_m) / self.loss_width_m)))

    def rx_dbm(self, dist_m: float, walls: list[Wall], rng: np.random.Generator) -> float:
        loss = sum(w.loss_db for w in walls)
        return float(-40.0 - 20.0 * np.log10(max(dist_m, 1.0)) - loss + rng.normal(0.0, 1.5))


@dataclass(frozen=True)
class RangeLabel:
    """What one simulated range was made of (a side output, never part of the log)."""

    t: float
    a: str
    b: str
    true_m: float
    noise_m: float
    nlos_m: float
    walls: int
    nlos_walls: int
    outlier_m: float


class RangeChannel:
    """The range errors of one run under a profile; NLOS episodes persist per (link, wall)."""

    def __init__(self, profile: RadioProfile, rng: np.random.Generator) -> None:
        self.profile, self.rng = profile, rng
        self._episodes: dict[tuple[str, str, Wall], tuple[float, float]] = {}  # until, excess

    def measure(
        self,
        t_s: float,
        a: str,
        b: str,
        dist_m: float,
        walls: list[Wall],
        outlier_scale: float = 1.0,
    ) -> tuple[float, RangeLabel]:
        """One range of the true distance `dist_m` at time `t_s` (s since the run started);
        `outlier_scale` scales the profile's outlier rate for this link."""
        p, rng = self.profile, self.rng
        noise = float(rng.normal(0.0, p.sigma_at(dist_m)))
        excess = [self._excess(t_s, a, b, w) for w in walls]
        if p.multipath_prob > 0.0 and rng.random() < p.multipath_prob:
            noise -= _truncated_exponential(p.multipath_mean_m, p.multipath_max_m, rng)
        rate = p.outlier_prob * outlier_scale
        outlier = (
            float(rng.uniform(p.outlier_min_m, p.outlier_max_m)) if rng.random() < rate else 0.0
        )
        nlos = float(sum(excess))
        label = RangeLabel(
            t_s, a, b, dist_m, noise, nlos, len(walls), sum(e > 0 for e in excess), outlier
        )
        return max(0.0, dist_m + noise + nlos + outlier), label

    def _excess(self, t_s: float, a: str, b: str, wall: Wall) -> float:
        if self.profile.nlos_coherence_s <= 0.0:
            return self._draw_excess(wall)
        key = (min(a, b), max(a, b), wall)
        until, excess = self._episodes.get(key, (-np.inf, 0.0))
        if t_s >= until:
            excess = self._draw_excess(wall)
            coherence = self.profile.nlos_coherence_s
            self._episodes[key] = (t_s + float(self.rng.exponential(coherence)), excess)
        return excess

    def _draw_excess(self, wall: Wall) -> float:
        """A crossing's excess: 0 (clear) or, with `nlos_share`, the profile's NLOS draw."""
        p, rng = self.profile, self.rng
        if rng.random() >= p.nlos_share:
            return 0.0
        if p.nlos_mode == "uniform":
            return float(rng.uniform(p.nlos_min_m, p.nlos_max_m))
        return _truncated_exponential(p.nlos_scale * wall.bias_m, p.nlos_max_m, rng)


def _truncated_exponential(mean_m: float, max_m: float, rng: np.random.Generator) -> float:
    """An exponential draw of scale `mean_m` conditioned on being below `max_m`."""
    u = rng.random()
    if mean_m <= 0:
        return 0.0
    return float(-mean_m * np.log1p(-u * (1.0 - np.exp(-max_m / mean_m))))


def gps_errors(profile: RadioProfile, n: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """The errors (n x 3, m) of `n` GPS fixes `dt_s` apart: Gauss-Markov bias + white noise."""
    axis_sigma = np.array([0.75, 0.75, 1.0]) * profile.gps_bias_m * profile.gps_bias_scale
    phi = np.exp(-dt_s / profile.gps_tau_s)
    walk = profile.gps_walk_m_sqrt_s * np.sqrt(dt_s)
    bias = rng.normal(0.0, axis_sigma)
    out = np.empty((n, 3))
    for k in range(n):
        if walk > 0.0:
            bias = bias + rng.normal(0.0, walk, 3)
        else:
            bias = phi * bias + np.sqrt(1 - phi**2) * rng.normal(0.0, axis_sigma)
        out[k] = bias + rng.normal(0.0, profile.gps_white_m, 3)
    return out


@functools.lru_cache(maxsize=64)
def _wall_ends(walls: tuple[Wall, ...]) -> np.ndarray:
    return np.array([[w.x1, w.y1, w.x2, w.y2] for w in walls], dtype=float).reshape(-1, 4)


def crossed_walls(
    world_p_from: np.ndarray, world_p_to: np.ndarray, walls: tuple[Wall, ...]
) -> np.ndarray:
    """Which of `walls` (columns) the straight path from each of `world_p_from` (rows; n x 2
    or 3, or one point) to `world_p_to` crosses in plan view: each end strictly on either
    side of the wall's line, and the wall's ends strictly on either side of the path's
    (touching is not crossing)."""
    ends = _wall_ends(walls)
    a, b = ends[:, 0:2], ends[:, 2:4]  # (m, 2)
    p = np.atleast_2d(np.asarray(world_p_from, dtype=float))[:, None, :2]  # (n, 1, 2)
    q = np.asarray(world_p_to, dtype=float)[:2]
    d1, d2 = _orient(a, b, p), _orient(a, b, q)
    d3, d4 = _orient(p, q, a), _orient(p, q, b)
    return np.asarray((d1 * d2 < 0) & (d3 * d4 < 0))


def _orient(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The sign of the turn u -> v -> w (broadcast over leading axes)."""
    return np.asarray(
        (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
        - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])
    )
