"""What the graph builder hands a solver: the factors and values added since the last take,
the ranges in them (for their residuals after the solve) and the interpolated ranges whose
weights the solver re-decides."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import gtsam

from factors import RangeEnd
from fgloc.estimator.chains import Keyframe


class AddResult(Enum):
    ADDED = "added"
    DEFERRED = "deferred"
    TOO_OLD = "too old"


@dataclass
class AddedRange:
    """A range that went into the graph, kept to compute its residual after the solve."""

    t: float
    a: str
    b: str
    range_m: float
    sigma_m: float
    end_a: RangeEnd
    end_b: RangeEnd
    weight: float = 1.0  # the robust weight it was given from its innovation
    innovation_m: float | None = None
    innovation_sigma_m: float | None = None
    interpolated: bool = False  # its factor holds `weight` (no kernel; `Reweighable`)


@dataclass
class Reweighable:
    """An interpolated range, whose factor cannot carry a robust kernel: its weight is kept
    here and re-decided at the current estimate (`build(weight)` makes its factor anew).
    `slot` is its place in the delta's factors; the solver fills in `index`, its place in the
    solver's graph."""

    t: float
    range_m: float
    sigma_m: float  # the range's own sigma
    kernel_sigma_m: float  # the width the Huber kernel is taken at (the innovation's sigma)
    weight: float
    end_a: RangeEnd
    end_b: RangeEnd
    link: tuple[str, str]  # the nodes it is between
    build: Callable[[float, float, float], gtsam.NonlinearFactor]  # weight, offset, sigma
    slot: int
    index: int = -1
    offset_m: float = 0.0  # taken off `range_m` in its factor (the link's excess)


@dataclass
class GraphDelta:
    """What the builder added since the last `take()`: for one solver update."""

    factors: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    stamps: dict[int, float] = field(default_factory=dict)
    ranges: list[AddedRange] = field(default_factory=list)
    new_keyframes: dict[str, list[Keyframe]] = field(default_factory=dict)
    reweighable: list[Reweighable] = field(default_factory=list)
    removals: list[int] = field(default_factory=list)  # solver indices of replaced factors
    motion: list[Keyframe] = field(default_factory=list)  # motion priors added (slots set)


@dataclass
class Deferred:
    """A measurement waiting for its node's next keyframe; `add(t)` retries it at time t."""

    t: float
    nodes: tuple[str, ...]
    add: Callable[[float], AddResult]
