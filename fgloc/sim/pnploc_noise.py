"""TDoA noise families for the PnPLoc simulator (fgloc issue 24): what is wrong with one
arrival, built the same way as the TrackIO simulator's range families, so that a decision
tuned on the radio profile's model can be tried on noise it was not designed for.

A family replaces the radio profile's error of every arrival (its white noise, NLOS episodes
and outliers); which messages are heard, the clocks and the received power stay the run's,
so two families on one seed differ in their errors only. Every family has a white part of
the profile's σ at the distance over √2 per arrival (a two-way range has the profile's σ);
`strength` (`FAMILY@STRENGTH`, default 1) scales what the family adds:

- `gaussian`: the white part alone, its σ times the strength;
- `nlos-iid`: each wall an arrival crosses is NLOS with probability 0.4, drawn afresh for
  every arrival (a mixture), adding 0.2-1.5 m (uniform) times the strength;
- `nlos-episodes`: the same excess, held per (link, wall) for episodes of 20 s on average;
- `multipath`: an early-detected path on 15 % of arrivals (strength × 0.15 at most 1), a
  negative tail of mean 0.25 m (exponential, at most 1.5 m);
- `outliers`: a gross late first path on 3 % × strength of arrivals, 1-10 m;
- `sigma-wrong`: white noise of (1 + strength) times the σ the records declare;
- `heldout`: a mix defined once and never tuned on: σ × 1.5, NLOS per wall at 25 % in 5 s
  episodes of 0.1-1.0 m, multipath on 5 %, outliers on 1 %.

`None` (no `--noise`) is the profile's own model, bit-identical to before the families
existed: nothing here is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgloc.world.noise import parse_family
from fgloc.world.radio import RadioProfile, Wall

NOISE_FAMILIES = (
    "gaussian",
    "nlos-iid",
    "nlos-episodes",
    "multipath",
    "outliers",
    "sigma-wrong",
    "heldout",
)
TUNING_FAMILIES = tuple(f for f in NOISE_FAMILIES if f != "heldout")
NLOS_SHARE = 0.4
NLOS_RANGE_M = (0.2, 1.5)
EPISODE_S = 20.0
MULTIPATH_SHARE, MULTIPATH_MEAN_M, MULTIPATH_MAX_M = 0.15, 0.25, 1.5
OUTLIER_SHARE, OUTLIER_RANGE_M = 0.03, (1.0, 10.0)


@dataclass(frozen=True)
class NoiseSpec:
    family: str
    strength: float = 1.0

    def __str__(self) -> str:
        return self.family if self.strength == 1.0 else f"{self.family}@{self.strength:g}"


def parse_noise(spec: str | None) -> NoiseSpec | None:
    """`FAMILY` or `FAMILY@STRENGTH` (strength > 0); None or `profile` for the radio
    profile's own model; a `ConfigError` naming the families otherwise."""
    if spec is None or spec.strip() in ("", "profile"):
        return None
    return NoiseSpec(*parse_family(spec, NOISE_FAMILIES))


def noise_specs(spec: str) -> list[NoiseSpec | None]:
    """A comma list of families (`all`: every family, `tuning`: all but `heldout`;
    `profile`: the radio profile's own model)."""
    if spec == "all":
        return [NoiseSpec(f) for f in NOISE_FAMILIES]
    if spec == "tuning":
        return [NoiseSpec(f) for f in TUNING_FAMILIES]
    return [parse_noise(s) for s in spec.split(",") if s.strip()]


@dataclass
class _Mix:
    white: float = 1.0  # times the profile's σ
    nlos_share: float = 0.0
    nlos_m: tuple[float, float] = NLOS_RANGE_M
    episode_s: float = 0.0  # 0: drawn per arrival
    multipath_share: float = 0.0
    outlier_share: float = 0.0


def _mix(spec: NoiseSpec) -> _Mix:
    s = spec.strength
    lo, hi = NLOS_RANGE_M
    return {
        "gaussian": _Mix(white=s),
        "nlos-iid": _Mix(nlos_share=NLOS_SHARE, nlos_m=(s * lo, s * hi)),
        "nlos-episodes": _Mix(nlos_share=NLOS_SHARE, nlos_m=(s * lo, s * hi), episode_s=EPISODE_S),
        "multipath": _Mix(multipath_share=min(1.0, s * MULTIPATH_SHARE)),
        "outliers": _Mix(outlier_share=min(1.0, s * OUTLIER_SHARE)),
        "sigma-wrong": _Mix(white=1.0 + s),
        "heldout": _Mix(
            white=1.5 * s,
            nlos_share=0.25,
            nlos_m=(0.1 * s, 1.0 * s),
            episode_s=5.0,
            multipath_share=0.05,
            outlier_share=0.01,
        ),
    }[spec.family]


@dataclass
class ArrivalNoise:
    """The errors of one run's arrivals under a family, from its own generator."""

    spec: NoiseSpec
    profile: RadioProfile
    rng: np.random.Generator
    mix: _Mix = field(init=False)
    _episodes: dict[tuple[str, str, Wall], tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.mix = _mix(self.spec)

    def error_m(self, t_s: float, tx: str, rx: str, dist_m: float, walls: list[Wall]) -> float:
        """What the arrival from `tx` at `rx` at `t_s` is off by (m); `walls` are the real
        walls it crosses."""
        m, rng = self.mix, self.rng
        out = float(rng.normal(0.0, m.white * self.profile.sigma_at(dist_m) / np.sqrt(2.0)))
        if m.nlos_share:
            out += sum(self._nlos(t_s, tx, rx, wall) for wall in walls)
        if m.multipath_share and rng.random() < m.multipath_share:
            out -= min(float(rng.exponential(MULTIPATH_MEAN_M)), MULTIPATH_MAX_M, dist_m)
        if m.outlier_share and rng.random() < m.outlier_share:
            out += float(rng.uniform(*OUTLIER_RANGE_M))
        return out

    def _nlos(self, t_s: float, tx: str, rx: str, wall: Wall) -> float:
        m, rng = self.mix, self.rng
        if not m.episode_s:
            return float(rng.uniform(*m.nlos_m)) if rng.random() < m.nlos_share else 0.0
        key = (min(tx, rx), max(tx, rx), wall)
        until, excess = self._episodes.get(key, (-np.inf, 0.0))
        if t_s >= until:
            excess = float(rng.uniform(*m.nlos_m)) if rng.random() < m.nlos_share else 0.0
            self._episodes[key] = (t_s + float(rng.exponential(m.episode_s)), excess)
        return excess
