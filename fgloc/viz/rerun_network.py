"""The Rerun view of a Locate3D peer network: the nodes coloured by rigid group (undetermined
ones ringed), the anchors, each oriented node's body axes, the measured links (with angles
or range only), the plan's tree and critical links, the truth with error lines, 2-sigma
ellipsoids for a small network; the counts as a text document.

Entity tree: `world/nodes`, `world/undetermined`, `world/anchors`, `world/axes`,
`world/links/angles`, `world/links/range_only`, `world/plan/tree`, `world/plan/critical`,
`world/truth`, `world/truth/error`, `world/covariance`, `summary`. Static, or on the timeline
`time` (seconds, as every fgloc recording) where a frame has a time, so the epochs of a
walking network can be scrubbed. The colours of truth, errors and anchors, and the 2-sigma
ellipsoids, are those of every fgloc view (`fgloc.viz.style`). Every layer is one archetype
call, whatever the size of the network (a city:
30,000 nodes). The recording goes where a `RerunTarget` says, through `RerunVisualiser`
(which owns the sinks), so this module only logs.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from fgloc.core.errors import VisualiserError
from fgloc.core.records import Peer, Truth
from fgloc.systems.locate3d.network import NetworkResult
from fgloc.systems.locate3d.plan import EdgePlan
from fgloc.systems.locate3d.rigidity import Determinacy
from fgloc.viz import network_style as style
from fgloc.viz import style as view_style
from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser

TIMELINE = view_style.TIMELINE
LABEL_LIMIT = 300  # nodes labelled with their ids up to this many
COVARIANCE_LIMIT = 2000  # ellipsoids drawn up to this many nodes
UNDETERMINED_HALO = (160, 160, 160, 110)
AXIS_COLOURS = ((230, 40, 40), (40, 200, 60), (50, 90, 240))  # x (boresight), y, z
AXIS_SHARES = (1.0, 0.5, 0.5)
LINK_STYLES = {  # kind: entity, colour, radius (ui points)
    "angles": ("world/links/angles", (40, 200, 220, 150), 0.8),
    "range_only": ("world/links/range_only", (150, 150, 150, 90), 0.5),
    "tree": ("world/plan/tree", (250, 215, 110, 210), 1.2),  # pale gold: white is truth
    "critical": ("world/plan/critical", (255, 40, 220, 255), 2.5),
}
TRUTH_COLOUR = view_style.TRUTH
ERROR_COLOUR = view_style.ERROR


@dataclass
class NetworkFrame:
    """One epoch of a network: its solution, the peer records it was solved from, the plan
    they measured, the truth (optional), and the epoch's time (None: static)."""

    result: NetworkResult
    peers: Sequence[Peer]
    plan: EdgePlan | None = None
    truth: Sequence[Truth] = ()
    t: float | None = None


def network_blueprint() -> rrb.Blueprint:
    """The 3-D network on the left, the counts and the colours' legend on the right; the
    entity tree open, the time panel paused at the first epoch."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="network", origin="world"),
            rrb.TextDocumentView(name="summary", origin="summary"),
            column_shares=[4, 1],
        ),
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="paused"),
    )


def show_network(
    target: RerunTarget,
    result: NetworkResult,
    peers: Sequence[Peer],
    plan: EdgePlan | None = None,
    truth: Sequence[Truth] = (),
    epoch_t: float | None = None,
) -> None:
    """Log one network to `target` (on the `time` timeline at `epoch_t`, else static); a
    `serve` target stays up until Ctrl-C."""
    show_network_epochs(target, [NetworkFrame(result, peers, plan, truth, epoch_t)])


def show_network_epochs(target: RerunTarget, frames: Iterable[NetworkFrame]) -> None:
    """Log several epochs of a network into one recording, for scrubbing."""
    viz = RerunVisualiser(target, recording_name="fgloc-network", layout=network_blueprint())
    try:
        for frame in frames:
            log_network(viz.rec, frame)
        viz.finish()
    finally:
        viz.close()


def log_network(rec: rr.RecordingStream, frame: NetworkFrame) -> None:
    """Every layer of one epoch, one archetype call each."""
    state = frame.result.rigidity
    if state is None:
        raise VisualiserError("the network result has no rigidity decomposition to colour by")
    if frame.t is not None:
        rec.set_time(TIMELINE, duration=frame.t)
    scene = _Scene(frame.result)
    log = _Logger(rec, static=frame.t is None)
    _log_nodes(log, scene, state)
    _log_axes(log, scene, state)
    links, left_out = style.downsample_links(style.classify_links(frame.peers, frame.plan))
    for kind, (path, colour, radius) in LINK_STYLES.items():
        strips = scene.segments(getattr(links, kind))
        log(path, rr.LineStrips3D(strips, colors=colour, radii=-radius) if len(strips) else None)
    _log_truth(log, scene, style.truth_at(frame.truth, frame.t))
    _log_covariances(log, scene)
    no_heading = sum(1 for n in scene.nodes if n not in scene.oriented)
    local = sum(1 for e in frame.result.estimates if e.extra.get("frame", "world") != "world")
    n_nodes, n_anchors = len(scene.nodes), len(scene.anchors)
    text = style.summary_markdown(state, n_nodes, n_anchors, no_heading, local, links, left_out)
    log("summary", rr.TextDocument(text, media_type="text/markdown"))


class _Logger:
    """Logs static or at the current time; on a timeline an empty layer is cleared, so an
    epoch does not show what the last one had."""

    def __init__(self, rec: rr.RecordingStream, static: bool) -> None:
        self.rec, self.static = rec, static

    def __call__(self, path: str, archetype: rr.AsComponents | None) -> None:
        if archetype is not None:
            self.rec.log(path, archetype, static=self.static)
        elif not self.static:
            self.rec.log(path, rr.Clear(recursive=False))


class _Scene:
    """Every node's position (anchors included) in one array, and who has a heading."""

    def __init__(self, result: NetworkResult) -> None:
        self.estimates = {e.id: e for e in result.estimates}
        self.names = sorted(set(result.poses) | set(self.estimates))
        self.index = {n: k for k, n in enumerate(self.names)}
        self.xyz = np.array(
            [
                self.estimates[n].xyz if n in self.estimates else result.poses[n].translation()
                for n in self.names
            ],
            dtype=float,
        ).reshape(-1, 3)
        self.anchors = [n for n in self.names if n not in self.estimates]
        self.nodes = [n for n in self.names if n in self.estimates]
        self.poses = result.poses
        state = result.rigidity
        self.oriented = {n for n, e in self.estimates.items() if e.rpy is not None} | {
            a for a in self.anchors if state is not None and a in state.oriented
        }

    def at(self, names: Sequence[str]) -> np.ndarray:
        return self.xyz[[self.index[n] for n in names]].reshape(-1, 3)

    def segments(self, pairs: Sequence[style.Pair]) -> np.ndarray:
        """(k, 2, 3) line segments of the pairs whose ends both have a position."""
        ends = [
            (self.index[a], self.index[b]) for a, b in pairs if a in self.index and b in self.index
        ]
        return self.xyz[np.array(ends, dtype=int).reshape(-1, 2)]


def _log_nodes(log: _Logger, scene: _Scene, state: Determinacy) -> None:
    colours = style.group_colours(state)
    rgb = np.array([colours.get(state.group_of.get(n, -1), style.REFERENCE) for n in scene.nodes])
    labels = scene.nodes if len(scene.nodes) <= LABEL_LIMIT else None
    log(
        "world/nodes",
        rr.Points3D(scene.at(scene.nodes), colors=rgb.reshape(-1, 3), radii=-4.0, labels=labels)
        if scene.nodes
        else None,
    )
    loose = [n for n in scene.nodes if n not in state.placed]
    log(
        "world/undetermined",
        rr.Points3D(scene.at(loose), colors=UNDETERMINED_HALO, radii=-9.0) if loose else None,
    )
    log(
        "world/anchors",
        rr.Points3D(scene.at(scene.anchors), colors=style.ANCHOR, radii=-8.0, labels=scene.anchors)
        if scene.anchors
        else None,
    )


def _log_axes(log: _Logger, scene: _Scene, state: Determinacy) -> None:
    """Three arrows per oriented node, the body axes in the world (x the boresight)."""
    oriented = [n for n in scene.names if n in scene.oriented and n in scene.poses]
    if not oriented:
        log("world/axes", None)
        return
    length = style.axis_length(scene.xyz)
    turn = np.array([scene.poses[n].rotation().matrix() for n in oriented])  # body to world
    shares = np.array(AXIS_SHARES) * length
    vectors = np.einsum("nij,j->nji", turn, shares).reshape(-1, 3)  # rows: x, y, z per node
    origins = np.repeat(scene.at(oriented), 3, axis=0)
    colours = np.tile(np.array(AXIS_COLOURS), (len(oriented), 1))
    log("world/axes", rr.Arrows3D(origins=origins, vectors=vectors, colors=colours, radii=-1.0))


def _log_truth(log: _Logger, scene: _Scene, truth: dict[str, Truth]) -> None:
    """Truth points, and an error line from each estimate solved in the world frame."""
    if not truth:
        log("world/truth", None)
        log("world/truth/error", None)
        return
    xyz = np.array([t.xyz for t in truth.values()], dtype=float)
    log("world/truth", rr.Points3D(xyz, colors=TRUTH_COLOUR, radii=-2.5))
    ends = [
        (e.xyz, truth[n].xyz)
        for n, e in scene.estimates.items()
        if n in truth and e.extra.get("frame", "world") == "world"
    ]
    strips = np.array(ends, dtype=float).reshape(-1, 2, 3)
    log("world/truth/error", rr.LineStrips3D(strips, colors=ERROR_COLOUR, radii=-1.0))


def _log_covariances(log: _Logger, scene: _Scene) -> None:
    """2-sigma ellipsoids, for a network of at most `COVARIANCE_LIMIT` nodes."""
    with_cov = [e for e in scene.estimates.values() if e.cov is not None]
    if not with_cov or len(scene.nodes) > COVARIANCE_LIMIT:
        log("world/covariance", None)
        return
    half_sizes, quaternions = view_style.ellipsoid_axes(np.array([e.cov for e in with_cov]))
    ellipsoids = rr.Ellipsoids3D(
        centers=np.array([e.xyz for e in with_cov], dtype=float),
        half_sizes=half_sizes,
        quaternions=quaternions,  # x, y, z, w
        colors=(110, 140, 180, 50),
        fill_mode=rr.components.FillMode.MajorWireframe,
    )
    log("world/covariance", ellipsoids)
