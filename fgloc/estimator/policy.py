"""The seam between a localisation system and the estimator.

A `Policy` decides how records become graph content (which are usable now, when a node
enters the graph, how a measurement is weighed and gated, when a silent node leaves), and
keeps every node's status: `frontend.Frontend` is the estimator's one policy, and it knows
no system. A system (TrackIO, PnPLoc: `fgloc.systems.*.plugin`) plugs into it as a
`Plugin`: the records of its own types (PnPLoc's overheard exchanges become TDoAs, TrackIO's
regions), its per-round decisions (TrackIO's turn detectors, mirror hypotheses at entry,
silence monitors; PnPLoc's anchor selection, its errors shared among a tag's TDoAs, its
TDoA-only entry) and its reports (PnPLoc's per-estimate GDOP). The estimator takes the
plug-ins' factories as an argument; `fgloc.pipeline.loop.make_tracker` composes them.
Locate3D does not plug in: it is an offline network solver of its own
(`fgloc.systems.locate3d`, `fgloc network`).

`advance` is the one round loop both solvers run: the online tracker then updates its
fixed-lag window, the offline smoother its whole-history graph.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Fix, Range, Record, Tdoa, record_time
from fgloc.core.results import NodeStatus, RangeResidual
from fgloc.estimator.chains import MotionModel
from fgloc.estimator.delta import AddResult
from fgloc.estimator.graph import GraphBuilder
from fgloc.estimator.initialize import Aperture, LvSolution
from fgloc.estimator.pending import PendingNode


@dataclass(frozen=True)
class EntryChoice:
    """A plug-in's choice among the fits a node could enter with: `chosen` is the fit to
    enter with (None: wait, `reason` says why); `report` goes into the node's status."""

    chosen: LvSolution | None
    reason: str = ""
    report: dict[str, object] | None = None
    contradiction: str | None = None  # what the plug-in's own evidence found against it


@dataclass(frozen=True)
class RoundEvents:
    """What a round's records did besides the graph additions (`advance` returns them): the
    nodes that entered and left, the spans where a plug-in found a node's motion changed
    (node, from, to: the solver loosens its motion priors there), the ranges that failed the
    innovation gate (for the viewer) and the same ranges with their sigma (for a smoother to
    judge again at its solution)."""

    entered: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    breaks: list[tuple[str, float, float]] = field(default_factory=list)
    outliers: list[RangeResidual] = field(default_factory=list)
    gated: list[tuple[Range, float]] = field(default_factory=list)


@dataclass(frozen=True)
class RangeInnovation:
    """A range between two tracked nodes, before it goes in or is gated: each end's
    prediction at its time, that prediction's horizontal variance, the range's innovation
    and the innovation's sigma."""

    rec: Range
    sigma: float
    predicted: dict[str, np.ndarray]
    var_h: dict[str, float]
    innovation: float
    sigma_innovation: float


Refit = Callable[[np.ndarray, np.ndarray], LvSolution | None]  # (guess p, guess v) -> fit


class Plugin:
    """A system's part in the frontend's decisions. Every hook does nothing by default; the
    frontend calls each plug-in's hook, in the order the plug-ins were given, at one fixed
    point of its work (named in the hook's docstring). A plug-in is built by its factory
    with the configuration and the frontend (its host: the graph builder, the counts, the
    nodes' status)."""

    @staticmethod
    def routes(record: Record) -> tuple[str, ...] | None:
        """For an engine that shares the nodes out among graphs (the decoupled tracker): the
        nodes `record` concerns, whose graph it goes to; () for every graph (a part of the
        world, as an anchor is); None if the record is not this system's."""
        return None

    def take(self, record: Record) -> bool:
        """A record of a type no measurement model knows: True if the plug-in used it."""
        return False

    def observe_time(self, t: float) -> None:
        """Any timed record arrived: the log's clock is at `t`."""

    def heard_fix(self, rec: Fix) -> None:
        """A fix of a node (not an anchor) arrived."""

    def heard_anchor(self, node_id: str, t: float) -> None:
        """A range to an anchor arrived."""

    def innovation(self, t: float, movers: tuple[str, ...], evidence_m: float) -> None:
        """A measurement passed the innovation gate: `evidence_m` is what its innovation
        says of a change of motion of the `movers` (the prediction's own doubt taken out)."""

    def range_innovation(self, seen: RangeInnovation) -> None:
        """A range between two tracked nodes, before it goes in or is gated."""

    def tdoa_innovation(self, rec: Tdoa, innovation: float, sigma: float, kept: bool) -> None:
        """A TDoA between tracked ends was gated: its innovation against the ends'
        predictions, its own sigma (the prediction's doubt not in it) and whether it passed."""

    def admits_tdoa(self, rec: Tdoa, t: float) -> bool:
        """A TDoA between tracked ends: False drops it (the plug-in counts why)."""
        return True

    def tdoa_sigma(self, rec: Tdoa, t: float, sigma: float) -> float:
        """The sigma a TDoA that passed its gate goes in with."""
        return sigma

    def enter(self, node: PendingNode, now: float) -> bool | None:
        """A pending node with too few ranges for an aperture but with TDoAs: True if it
        entered, False if it was tried and waits (its status says why), None if not tried."""
        return None

    def choose_entry(
        self,
        node_id: str,
        sol: LvSolution,
        ap: Aperture,
        end_sigma_m: np.ndarray,
        refit: Refit,
        now: float,
    ) -> EntryChoice | None:
        """The fit an aperture's node enters with, among `sol` and others the plug-in finds
        (`refit` fits the same model from another start); None leaves `sol`."""
        return None

    def retire(self, node_id: str) -> None:
        """A node's chain was dropped (silent too long)."""

    def warnings(self) -> list[str]:
        """What the plug-in has to tell the user, after the frontend's own warnings."""
        return []

    def estimate_extra(self, node_id: str, world_p: np.ndarray) -> dict[str, object]:
        """Fields the plug-in adds to a node's estimate at `world_p`."""
        return {}

    def history(self, kind: str) -> list[tuple[str, float]]:
        """(node, t) of every event of `kind` so far (TrackIO's: "turn", "maneuver")."""
        return []


class Host(Protocol):
    """What the frontend's parts (`lifecycle.Lifecycle`, `absolute.Absolute`) use of it."""

    config: EstimatorConfig
    builder: GraphBuilder
    status: dict[str, NodeStatus]
    pending: dict[str, PendingNode]
    counts: Counter[str]
    fixed_nodes: set[str]
    altitude_nodes: set[str]
    last_measured: dict[str, float]
    tracking_since: dict[str, float]
    plugins: list[Plugin]
    motion_scale: dict[str, float]
    stillness: Any  # fgloc.estimator.stillness.Stillness: forget(node_id) on a re-entry

    def warn(self, message: str) -> None: ...
    def touch(self, node_id: str, t: float) -> NodeStatus: ...
    def count_added(self, result: AddResult, kind: str) -> None: ...
    def motion_of(self, node_id: str) -> MotionModel: ...
    def now_tracking(self, node_id: str, t: float, reason: str) -> None: ...
    def replay(self, node: PendingNode, t0: float, measured: list[Range | Tdoa]) -> None: ...


# (configuration, the frontend hosting it) -> plug-in; a class or a picklable callable, so
# that the decoupled tracker's worker processes can build their own
PluginFactory = Callable[[EstimatorConfig, Any], Plugin]


class Policy(Protocol):
    counts: Counter[str]
    last_measured: dict[str, float]  # node -> newest measurement in the graph (s)
    tracking_since: dict[str, float]  # node -> when it last entered the graph (s)

    @property
    def turn_events(self) -> list[tuple[str, float]]: ...  # (node, t): a plug-in's turns
    def ingest(self, record: Record) -> None: ...
    def initialize_pending(self, now: float, budget: int | None = None) -> list[str]: ...
    def retire_lost(self, now: float) -> list[str]: ...
    def take_events(self) -> RoundEvents: ...
    def report(self) -> list[NodeStatus]: ...
    def warnings(self) -> list[str]: ...
    def warn(self, message: str) -> None: ...
    def geometry(self, node_id: str, world_p: np.ndarray) -> dict[str, object]: ...
    def reenter(self, found: Any, recent: list[Range]) -> None: ...  # selfcheck.Inconsistency


# (configuration, graph builder, a tracked node's position sigma in m, the plug-ins'
# factories) -> policy
PolicyFactory = Callable[
    [EstimatorConfig, GraphBuilder, Callable[[str], float], Sequence[PluginFactory]], Policy
]


def advance(
    policy: Policy,
    builder: GraphBuilder,
    records: Sequence[Record],
    now: float,
    entry_budget: int | None,
    window_start_s: float | None,
) -> RoundEvents:
    """One round: nodes silent too long leave (and re-enter when heard again); keyframes
    older than `window_start_s` are forgotten (a windowed solver is marginalising them, so
    nothing new attaches to them); the round's records go in, untimed ones (anchors) first;
    waiting nodes may enter (`entry_budget` aperture solves, None: all); measurements that
    waited for a keyframe attach. Returns the round's events (`RoundEvents`); what was
    added is in `builder.delta` for the solver to take."""
    lost = policy.retire_lost(now)
    if window_start_s is not None:
        builder.prune(window_start_s)
    for record in sorted(records, key=_untimed_first):
        policy.ingest(record)
    entered = policy.initialize_pending(now, budget=entry_budget)
    builder.flush_deferred(now)
    return replace(policy.take_events(), entered=entered, lost=lost)


def _untimed_first(record: Record) -> float:
    t = record_time(record)
    return -np.inf if t is None else t
