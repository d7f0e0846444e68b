"""What the estimators produce, as types that `io/`, `viz/` and the CLI import without the
estimators: a node's status, the outcome of one round, the residual of one range."""

from __future__ import annotations

from dataclasses import dataclass, field

from fgloc.core.records import Estimate


@dataclass
class NodeStatus:
    """Where a node stands: `pending` (not localisable yet, with the reason), `tracking`,
    `lost` (no measurement for a while), or `anchor`."""

    node_id: str
    state: str
    reason: str = ""
    first_t: float | None = None
    last_t: float | None = None
    measurements: int = 0
    ambiguous: bool = False
    undetermined: list[float] | None = None  # world direction the data leave open (unit)
    undetermined_sigma_m: float | None = None  # the position sigma along it
    hop: int | None = None  # TrackIO's hop this round (0: a UAV), where known
    hop_changes: int = 0  # how often the hop changed
    mirror: dict[str, object] | None = None  # mirror hypotheses at entry: which won, how, when
    self_checks: int = 0  # how often the self-check found the node inconsistent (re-entered)
    self_check: dict[str, object] | None = None  # the last time it did: when and why
    # other checks of its input that found something (a GPS jump, an anchor off its survey,
    # a return elsewhere): per check, its last finding (when, what, how often)
    checks: dict[str, dict[str, object]] = field(default_factory=dict)
    # what was fitted to the node's own data (e.g. its fix bias's walk), by name
    calibration: dict[str, object] = field(default_factory=dict)


@dataclass
class RangeResidual:
    """One range of the round after the solve: measured minus estimated distance, in m."""

    t: float
    a: str
    b: str
    range_m: float
    residual_m: float
    sigma_m: float
    weight: float = 1.0  # the robust weight its factor got (0: gated, not in the graph)
    innovation_m: float | None = None  # measured minus predicted, before the solve
    innovation_sigma_m: float | None = None  # the innovation's sigma (range and prediction)
    flag: str = ""  # what the estimator decided: "", "downweighted", "nlos" or "outlier"


RANGE_FLAGS = ("", "downweighted", "nlos", "outlier")


@dataclass
class NodeDiagnostics:
    """What the tracker did to one node this round, for the viewer's per-node plots."""

    motion_q_xy: float  # the motion noise of its newest interval, m^2/s^3 per axis
    turning: bool  # a turn detected (its motion priors loosened) this round or still on
    since_measured_s: float  # log time since it was last measured (a coverage gap), s


@dataclass
class RoundResult:
    """One online update: the estimates it produced and what happened to the nodes."""

    t: float
    estimates: list[Estimate]
    residuals: list[RangeResidual] = field(default_factory=list)
    latency_s: float = 0.0
    entered: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    diagnostics: dict[str, NodeDiagnostics] = field(default_factory=dict)
