"""Measurement models keyed by the log format's record type: which nodes a record names (its
ends, in the order of the factor's keys), the dimension of its residual, a default sigma, and
how its GTSAM factor is built on the ends' position keys at the record's own time.

The graph builder is generic over these: it finds each end's state at the record's time (an
anchor's point, a keyframe, or an interpolation between two keyframes) and hands the keys to
`build`. A new measurement type is one module here (residual, Jacobians, factor) and one
`register` call; see the README's "Adding a measurement type".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.altitude import altitude_factor
from factors.cv_range import RangeEnd, cv_range_factor
from factors.noise import RobustKernel, robust_noise
from factors.tdoa import tdoa_factor

# the robust kernel a factor carries, when it can carry one: (kernel, width in sigmas)
Kernel = tuple[RobustKernel, float] | None
# (position keys of the ends, measured value, sigma, kernel) -> factor
FactorBuild = Callable[[Sequence[int], np.ndarray, float, Kernel], gtsam.NonlinearFactor]


@dataclass(frozen=True)
class MeasurementModel:
    """One measurement type. `ends` are the record's fields that name nodes, `value` the
    field holding the measured value; `native` says whether `build` makes a native factor."""

    kind: str
    ends: tuple[str, ...]
    value: str
    dim: int
    default_sigma: float
    build: FactorBuild
    native: bool

    def nodes(self, record: object) -> tuple[str, ...]:
        return tuple(str(getattr(record, name)) for name in self.ends)

    def measured(self, record: object) -> np.ndarray:
        return np.atleast_1d(np.asarray(getattr(record, self.value), dtype=float))


MODELS: dict[str, MeasurementModel] = {}


def _noise(sigma_m: float, kernel: Kernel) -> gtsam.noiseModel.Base:
    if kernel is None:
        return gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
    return robust_noise(sigma_m, kernel[0], kernel[1])


def register(model: MeasurementModel) -> MeasurementModel:
    """Add (or replace) the model of a record type."""
    MODELS[model.kind] = model
    return model


def model_of(kind: str) -> MeasurementModel | None:
    return MODELS.get(kind)


register(
    MeasurementModel(
        kind="range",
        ends=("a", "b"),
        value="range",
        dim=1,
        default_sigma=0.1,
        build=lambda keys, z, sigma, kernel: cv_range_factor(
            RangeEnd(keys[0]), RangeEnd(keys[1]), float(z[0]), _noise(sigma, kernel)
        ),
        native=True,
    )
)
register(
    MeasurementModel(
        kind="altitude",
        ends=("id",),
        value="z",
        dim=1,
        default_sigma=0.5,
        build=lambda keys, z, sigma, kernel: altitude_factor(
            keys[0], None, 0.0, float(z[0]), sigma
        ),
        native=True,
    )
)
register(
    MeasurementModel(
        kind="tdoa",
        ends=("tag", "a", "b"),
        value="tdoa",
        dim=1,
        default_sigma=0.15,
        build=lambda keys, z, sigma, kernel: tdoa_factor(
            keys[0], keys[1], keys[2], float(z[0]), _noise(sigma, kernel)
        ),
        native=False,
    )
)
