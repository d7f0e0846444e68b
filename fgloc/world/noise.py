"""Noise families: range and GPS errors of shapes the estimator was not designed for.

A radio profile (`fgloc.world.radio.PROFILES`) fixes how noisy the radio is; a family changes
the *shape* of its errors, so that every decision can be measured on noise it was not tuned
on. A family is applied to a profile by name, `PROFILE+FAMILY[@STRENGTH]` (`typical+nlos-iid`,
`harsh+outliers@2`): the profile gives the white noise's σ and the GPS's bias, the family
replaces the error process. Strength 1 is the family's reference level; 0.5 and 2 halve and
double what the family is about.

- `gaussian`: white noise only (σ × strength), GPS as the profile's.
- `nlos-iid`: positive NLOS excess drawn independently per range, on 40 % × strength of wall
  crossings, uniform in 0.2..1.5 × strength m (the independent TrackIO simulation's), and
  1 % gross outliers.
- `nlos-episodes`: the same excess persisting per (link, wall) for episodes of mean
  20 s × strength.
- `multipath`: a negative tail: 20 % × strength of ranges shortened by an exponential of mean
  0.15 × strength m (at most 0.6 m), as an early path detected before the direct one.
- `outliers`: 3 % × strength of ranges 1..20 m too long.
- `gps-walk`: the GPS bias a random walk of 0.3 × strength m/√s from the profile's bias.
- `gps-gm`: the GPS bias Gauss-Markov with a 20 s / strength time constant and 1.5 × strength
  the profile's bias, the fix's declared σ still the profile's.
- `sigma-wrong`: the actual white noise (1 + strength) × what a range record declares.
- `heldout`: a mix of them at levels of its own. No estimator decision may be tuned on it;
  benchmarks report it beside the others.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

from fgloc.core.errors import ConfigError

# a `fgloc.world.radio.RadioProfile` (radio imports this module, so it is not named here)
Profile = TypeVar("Profile", bound=Any)

FAMILIES: tuple[str, ...] = (
    "gaussian",
    "nlos-iid",
    "nlos-episodes",
    "multipath",
    "outliers",
    "gps-walk",
    "gps-gm",
    "sigma-wrong",
    "heldout",
)
TUNING_FAMILIES: tuple[str, ...] = tuple(f for f in FAMILIES if f != "heldout")
MAX_STRENGTH = 10.0


def split_name(name: str) -> tuple[str, str | None, float]:
    """`typical+nlos-iid@2` as (`typical`, `nlos-iid`, 2.0); a plain profile's family is None.
    A `ConfigError` names the choices for an unknown family or a bad strength."""
    base, plus, rest = name.partition("+")
    if not plus:
        return base, None, 1.0
    family, strength = parse_family(rest, FAMILIES, MAX_STRENGTH)
    return base, family, strength


def parse_family(
    text: str, families: tuple[str, ...], max_strength: float = math.inf
) -> tuple[str, float]:
    """`FAMILY` or `FAMILY@STRENGTH` as (family, strength), strength in (0, `max_strength`]
    (1 if not given); a `ConfigError` naming the families, or saying what is wrong with the
    strength. The radio's families and PnPLoc's arrival families (`fgloc.sim.pnploc_noise`)
    are both named so."""
    family, at, strength_text = text.strip().partition("@")
    if family not in families:
        raise ConfigError(
            f"unknown noise family '{family}': use one of {', '.join(families)} "
            "(optionally @STRENGTH)"
        )
    if not at:
        return family, 1.0
    try:
        strength = float(strength_text)
    except ValueError:
        raise ConfigError(f"noise strength '{strength_text}' is not a number") from None
    if not 0.0 < strength <= max_strength:  # also refuses nan
        raise ConfigError(f"noise strength {strength_text} is not in (0, {max_strength:g}]")
    return family, strength


def apply_family(profile: Profile, family: str, s: float) -> Profile:
    """The profile with its error process replaced by the family's at strength `s`."""
    quiet = dataclasses.replace(
        profile, name=f"{profile.name}+{family}@{s:g}", nlos_share=0.0, outlier_prob=0.0
    )
    if family == "gaussian":
        return quiet.scaled(profile.sigma_m * s)
    if family in ("nlos-iid", "nlos-episodes"):
        return dataclasses.replace(
            quiet,
            nlos_share=min(0.4 * s, 0.95),
            nlos_mode="uniform",
            nlos_min_m=0.2 * s,
            nlos_max_m=1.5 * s,
            nlos_coherence_s=0.0 if family == "nlos-iid" else 20.0 * s,
            outlier_prob=0.01 if family == "nlos-iid" else 0.0,
        )
    if family == "multipath":
        return dataclasses.replace(
            quiet, multipath_prob=min(0.2 * s, 0.9), multipath_mean_m=0.15 * s
        )
    if family == "outliers":
        return dataclasses.replace(
            quiet, outlier_prob=min(0.03 * s, 0.5), outlier_min_m=1.0, outlier_max_m=20.0
        )
    if family == "gps-walk":
        return dataclasses.replace(quiet, gps_walk_m_sqrt_s=0.3 * s)
    if family == "gps-gm":
        return dataclasses.replace(quiet, gps_tau_s=20.0 / s, gps_bias_scale=1.5 * s)
    if family == "sigma-wrong":
        return dataclasses.replace(quiet, declared_sigma_scale=1.0 / (1.0 + s))
    # heldout: iid NLOS on a third of crossings, short episodes on top, a multipath tail,
    # 2 % outliers, a walking GPS bias, declared sigma 0.7x the actual
    return dataclasses.replace(
        quiet,
        nlos_share=min(0.33 * s, 0.95),
        nlos_mode="uniform",
        nlos_min_m=0.1 * s,
        nlos_max_m=1.2 * s,
        nlos_coherence_s=4.0,
        multipath_prob=min(0.1 * s, 0.9),
        multipath_mean_m=0.1 * s,
        outlier_prob=min(0.02 * s, 0.5),
        outlier_max_m=15.0,
        gps_walk_m_sqrt_s=0.2 * s,
        declared_sigma_scale=0.7,
    )
