"""One view style for every fgloc recording (TrackIO, PnPLoc, Locate3D): the node classes
and their colours, the colours of truth, errors, anchors and ranges, the covariance
ellipsoids, and the entity paths the views share. No rerun here (`fgloc.viz.trackio_view`
turns it into a view and its legend).

docs/rerun-view.md documents these; keep the two in step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

Color = tuple[int, int, int]
Rgba = tuple[int, int, int, int]

TIMELINE = "time"  # seconds of the log's clock
SIGMA_SCALE = 2.0  # covariance ellipsoids at two sigma
TRAIL_S = 10.0  # trails and truth are shown over the last this many seconds


@dataclass(frozen=True)
class NodeClass:
    class_id: int
    label: str
    color: Color


UNKNOWN = NodeClass(0, "node, hop not known", (170, 170, 170))
UAV = NodeClass(1, "UAV (hop 0)", (40, 120, 255))
HOP1 = NodeClass(2, "hop 1: hears a UAV", (40, 200, 90))
HOP2 = NodeClass(3, "hop 2: through a hop-1 node", (180, 100, 255))
HOP3 = NodeClass(4, "hop 3 or more", (255, 90, 170))
TAG = NodeClass(5, "TDoA tag (PnPLoc)", (0, 200, 220))
ANCHOR = NodeClass(6, "anchor / beacon (fixed)", (240, 150, 20))
CLASSES = (UNKNOWN, UAV, HOP1, HOP2, HOP3, TAG, ANCHOR)

TRUTH: Color = (255, 255, 255)  # white: nothing else in a 3-D view is
ERROR: Rgba = (255, 60, 60, 200)  # estimate -> truth
FLAGGED: Color = (255, 40, 40)  # a range the estimator gated or down-weighted, on plots

# a range's line by its residual in sigmas: within 1, 2, 3, beyond; gated (not in the graph)
RESIDUAL_BANDS: tuple[tuple[float, Rgba], ...] = (
    (1.0, (200, 200, 200, 200)),
    (2.0, (250, 220, 60, 200)),
    (3.0, (255, 140, 0, 230)),
    (float("inf"), (255, 40, 40, 255)),
)
GATED: Rgba = (255, 0, 255, 255)
RESIDUAL_CLIP = 4.0  # the residual plots' y-range, in sigmas; beyond it is counted apart


def node_class(node_id: str, hop: int | None, tdoa: bool = False) -> NodeClass:
    """A node's class: a TDoA tag, its TrackIO hop (0: a UAV), or unknown."""
    if tdoa:
        return TAG
    if hop is None:
        return UAV if node_id.startswith("uav") else UNKNOWN
    return (UAV, HOP1, HOP2)[hop] if hop < 3 else HOP3


def residual_color(z: float, gated: bool = False) -> Rgba:
    """The colour of a range's line, from its residual in sigmas."""
    if gated:
        return GATED
    return next(color for bound, color in RESIDUAL_BANDS if abs(z) <= bound)


def ellipsoid_axes(covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The `SIGMA_SCALE`-sigma ellipsoids of (n, 3, 3) covariances (m^2): half sizes (n, 3),
    m, and rotations as quaternions (n, 4), x, y, z, w."""
    w, V = np.linalg.eigh(np.asarray(covs, dtype=float).reshape(-1, 3, 3))
    V[np.linalg.det(V) < 0, :, 0] *= -1.0  # a rotation, not a reflection
    return SIGMA_SCALE * np.sqrt(np.maximum(w, 1e-8)), Rotation.from_matrix(V).as_quat()


def link_name(a: str, b: str) -> str:
    """A link's entity name, the same for both directions."""
    return "-".join(sorted((a, b)))


# entity paths (the TrackIO and PnPLoc view; Locate3D's are in `fgloc.viz.rerun_network`)
ANCHORS = "world/anchors"
NODES = "world/nodes"  # world/nodes/<id>: the current estimate; /cov its ellipsoid
TRAILS = "world/trails"  # world/trails/<id>: its estimates over the last TRAIL_S
TRUTH_PATH = "world/truth"  # world/truth/<id>: its truth over the last TRAIL_S; /now a cube
ERRORS = "world/errors"  # this round: estimate -> truth
RANGES = "world/ranges"  # this round's ranges, coloured by residual
TDOA = "world/tdoa"  # world/tdoa/<tag>: the anchors a tag's TDoAs used this round
LEGEND = "legend"
RESIDUALS = "plots/residual_sigma"  # per link: residual / sigma (/flagged: gated or nlos)
WEIGHTS = "plots/weight"  # per link: the robust weight
FLAG_COUNTS = "plots/flags"  # per round: ranges gated, nlos, down-weighted, beyond the clip
INNOVATION = "plots/innovation"  # per node: RMS of its ranges' innovations / sigma
SINCE_MEASURED = "plots/since_measured_s"  # per node: a coverage gap grows it
MOTION = "plots/motion"  # per node: log10 of its motion noise q (m^2/s^3); /turn: 1 turning
LATENCY = "plots/latency_ms"  # /estimator: the update's own time; /live: arrival -> estimate
LINKS = "plots/links"  # a live run's links: reconnects, gaps, bad frames
GDOP = "plots/gdop"
