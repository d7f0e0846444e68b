"""The seam between a localisation system's rules and the estimator: a `Policy` decides how
records become graph content (which are usable now, when a node enters the graph, how a
measurement is weighed and gated, when a silent node leaves), and keeps every node's status.
`frontend.Frontend` is TrackIO's; PnPLoc's and Locate3D's plug in the same way.

`advance` is the one round loop both solvers run: the online tracker then updates its
fixed-lag window, the offline smoother its whole-history graph.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Range, Record, record_time
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.estimator.graph import GraphBuilder


class Policy(Protocol):
    counts: Counter[str]
    last_measured: dict[str, float]  # node -> newest measurement in the graph (s)
    tracking_since: dict[str, float]  # node -> when it last entered the graph (s)
    gated: list[tuple[Range, float]] | None  # dropped ranges, kept for a smoother if a list
    turn_events: list[tuple[str, float]]  # (node, t) where a detected turn began
    turn_breaks: list[tuple[str, float, float]]  # (node, from, to) of turns to act on
    round_outliers: list[RangeResidual]  # this round's ranges that failed the gate

    def ingest(self, record: Record) -> None: ...
    def initialize_pending(self, now: float, budget: int | None = None) -> list[str]: ...
    def retire_lost(self, now: float) -> list[str]: ...
    def report(self) -> list[NodeStatus]: ...
    def warnings(self) -> list[str]: ...
    def warn(self, message: str) -> None: ...
    def geometry(self, node_id: str, world_p: np.ndarray) -> dict[str, object]: ...


# (configuration, graph builder, a tracked node's position sigma in m) -> policy
PolicyFactory = Callable[[EstimatorConfig, GraphBuilder, Callable[[str], float]], Policy]


def advance(
    policy: Policy,
    builder: GraphBuilder,
    records: Sequence[Record],
    now: float,
    entry_budget: int | None,
    window_start_s: float | None,
) -> tuple[list[str], list[str]]:
    """One round: nodes silent too long leave (and re-enter when heard again); keyframes
    older than `window_start_s` are forgotten (a windowed solver is marginalising them, so
    nothing new attaches to them); the round's records go in, untimed ones (anchors) first;
    waiting nodes may enter (`entry_budget` aperture solves, None: all); measurements that
    waited for a keyframe attach. Returns the nodes that entered and those that left; what
    was added is in `builder.delta` for the solver to take."""
    lost = policy.retire_lost(now)
    if window_start_s is not None:
        builder.prune(window_start_s)
    for record in sorted(records, key=_untimed_first):
        policy.ingest(record)
    entered = policy.initialize_pending(now, budget=entry_budget)
    builder.flush_deferred(now)
    return entered, lost


def _untimed_first(record: Record) -> float:
    t = record_time(record)
    return -np.inf if t is None else t
