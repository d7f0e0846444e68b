"""Virtual anchors (Locate3D §3.2, §5.3): a camera's unlabelled tracks registered to nodes by
the correlation of their trajectories, and turned into `fix` records of those nodes.

A camera track is in the world frame (metres, small error); a node's trajectory comes from
the UWB estimator, noisier and possibly in the network's own local frame (an unknown yaw
about z and an offset, when the network has no anchors). Everything here is horizontal and
invariant to that yaw and offset: speed profile, stops, turns and the direction of motion
all enter through one fitted rigid alignment.

The decision is a chi-square test, not a tuned score. Both series are sampled on a common
grid of `grid_s` (about the correlation time of the estimator's error, so that samples are
close to independent); the best yaw and offset (2-D Procrustes) map the track onto the node
and the residual, in units of sqrt(node_sigma² + camera_sigma²), is chi-square with 2M - 3
degrees of freedom if the two are the same person. A track is registered to a node when

1. they overlap for at least `min_overlap_s`;
2. the residual passes the test at level `alpha` (a true pair fails it with that chance);
3. the track's motion is informative: a straight walk at constant speed (or standing) is
   rejected at level `beta_motion`, so that another person walking the same way cannot pass;
4. it is unambiguous in both directions: every other node overlapping the track, and every
   other person's track overlapping the node, is rejected at level `beta`, at the pair's yaw
   with a free offset (the node trajectories given together share one frame), over the
   time it shares with the pair. A track never within `together_m` of the pair's track is
   no rival: it could only be the node's person if the pair's match were a coincidence,
   which 3. rules out; people whose motion is alike (a pair walking side by side, a queue)
   walk close together. A track within the camera noise of the pair's track throughout is
   the same person (seen twice, by a second camera) and no rival either;
5. it is one-to-one: no track registers to two nodes, no node to two tracks at once.

The reported `score` is the cosine similarity of the aligned motion (the paper's measure).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.stats import chi2

from fgloc.core.records import CAMERA_SIGMA_M, CameraTrack, Estimate, Fix

TrackKey = tuple[str, str]  # (camera, track)
NodeTrajectories = Mapping[str, tuple[np.ndarray, np.ndarray]]  # id -> times (N,), xyz (N, 3)


@dataclass(frozen=True)
class RegistrationParams:
    node_sigma_m: float = 0.4  # node trajectory error, one sigma per horizontal axis
    grid_s: float = 1.0
    max_gap_s: float = 2.0  # no interpolation across a longer gap in either series
    min_overlap_s: float = 15.0
    alpha: float = 0.01
    beta: float = 1e-4
    beta_motion: float = 1e-6
    min_rival_samples: int = 3
    together_m: float = 3.0  # people who move alike walk this close (a pair, a queue)


@dataclass(frozen=True)
class Registration:
    """Track (`camera`, `track`) is node `node`'s person, judged over [t0_s, t1_s].

    `p_value` is the pair's consistency, `rival_p` the largest p of any rival (0 without
    one); `local_yaw_rad` and `local_p_world_m` map world xy into the node's frame."""

    camera: str
    track: str
    node: str
    t0_s: float
    t1_s: float
    overlap_s: float
    score: float
    p_value: float
    rival_p: float
    local_yaw_rad: float
    local_p_world_m: tuple[float, float]


@dataclass(frozen=True)
class _Series:
    t_s: np.ndarray
    xy: np.ndarray

    def at(self, grid_s: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions at `grid_s` (linear interpolation) and which of them are valid."""
        last = len(self.t_s) - 1
        lo = np.clip(np.searchsorted(self.t_s, grid_s, side="right") - 1, 0, last)
        hi = np.minimum(lo + 1, last)
        inside = (grid_s >= self.t_s[0]) & (grid_s <= self.t_s[-1])
        valid = inside & (self.t_s[hi] - self.t_s[lo] <= max_gap_s)
        xy = np.column_stack([np.interp(grid_s, self.t_s, self.xy[:, k]) for k in range(2)])
        return xy, valid


@dataclass(frozen=True)
class PairFit:
    """A rigid alignment of world xy onto local xy: local = R(yaw) world + offset."""

    samples: int
    yaw_rad: float
    offset_m: np.ndarray
    chi2: float
    dof: int
    p_value: float
    score: float


def fit_pair(
    world_xy: np.ndarray, local_xy: np.ndarray, sigma_m: float, yaw_rad: float | None = None
) -> PairFit:
    """The least-squares yaw (free, or fixed at `yaw_rad`) and offset mapping `world_xy`
    onto `local_xy` (M, 2), and the chi-square test of the residual at `sigma_m` per axis."""
    w0, l0 = world_xy - world_xy.mean(0), local_xy - local_xy.mean(0)
    if yaw_rad is None:
        cross = float(np.sum(w0[:, 0] * l0[:, 1] - w0[:, 1] * l0[:, 0]))
        yaw_rad = float(np.arctan2(cross, float(np.sum(w0 * l0))))
        free = 3
    else:
        free = 2
    rot = _rot(yaw_rad)
    offset = local_xy.mean(0) - rot @ world_xy.mean(0)
    stat = float(np.sum((l0 - w0 @ rot.T) ** 2)) / sigma_m**2
    dof = max(1, 2 * len(world_xy) - free)
    score = _motion_cosine(world_xy @ rot.T, local_xy)
    return PairFit(len(world_xy), yaw_rad, offset, stat, dof, float(chi2.sf(stat, dof)), score)


def motion_p_value(world_xy: np.ndarray, t_s: np.ndarray, sigma_m: float) -> float:
    """The p-value of "a constant velocity (or standing)" for a track at `sigma_m` per axis:
    small when the track turns, stops or changes speed by more than the noise can explain."""
    design = np.column_stack([np.ones_like(t_s), t_s - t_s.mean()])
    coef, *_ = np.linalg.lstsq(design, world_xy, rcond=None)
    stat = float(np.sum((world_xy - design @ coef) ** 2)) / sigma_m**2
    return float(chi2.sf(stat, max(1, 2 * len(t_s) - 4)))


def _motion_cosine(a_xy: np.ndarray, b_xy: np.ndarray, lag: int = 3) -> float:
    """The cosine similarity of two motions: their displacements over `lag` samples (a few
    seconds, so that the node's noise does not swamp a step), stacked."""
    lag = max(1, min(lag, len(a_xy) - 1))
    va, vb = a_xy[lag:] - a_xy[:-lag], b_xy[lag:] - b_xy[:-lag]
    norm = float(np.sqrt(np.sum(va**2) * np.sum(vb**2)))
    return float(np.sum(va * vb)) / norm if norm > 0 else 0.0


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


# ---------------------------------------------------------------------------------------------
# inputs


def group_tracks(tracks: Iterable[CameraTrack]) -> dict[TrackKey, list[CameraTrack]]:
    """Camera records by (camera, track), each in time order."""
    out: dict[TrackKey, list[CameraTrack]] = defaultdict(list)
    for r in tracks:
        out[(r.camera, r.track)].append(r)
    return {k: sorted(v, key=lambda r: r.t) for k, v in out.items()}


def node_trajectories(estimates: Iterable[Estimate]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Node trajectories (times, xyz) from the estimator's `estimate` records."""
    by_node: dict[str, list[Estimate]] = defaultdict(list)
    for e in estimates:
        by_node[e.id].append(e)
    out = {}
    for node, rows in by_node.items():
        rows.sort(key=lambda e: e.t)
        out[node] = (np.array([e.t for e in rows]), np.array([e.xyz for e in rows], float))
    return out


def _track_series(records: list[CameraTrack]) -> tuple[_Series, float]:
    t_s = np.array([r.t for r in records])
    xy = np.array([r.xyz[:2] for r in records], float)
    sigma = float(np.median([r.sigma or CAMERA_SIGMA_M for r in records]))
    return _Series(t_s, xy), sigma


def _node_series(t_s: np.ndarray, xyz: np.ndarray) -> _Series:
    order = np.argsort(t_s, kind="stable")
    return _Series(np.asarray(t_s, float)[order], np.asarray(xyz, float)[order, :2])


# ---------------------------------------------------------------------------------------------
# registration


@dataclass(frozen=True)
class _Sampled:
    """One series on the common time grid: positions and where they are valid."""

    xy: np.ndarray
    valid: np.ndarray
    sigma_m: float = 0.0


@dataclass(frozen=True)
class _Candidate:
    track: TrackKey
    node: str
    mask: np.ndarray  # grid samples the pair shares
    fit: PairFit


def register_tracks(
    tracks: Iterable[CameraTrack],
    nodes: NodeTrajectories,
    params: RegistrationParams | None = None,
) -> list[Registration]:
    """Which camera tracks are which nodes' people (see the module docstring for the test).
    Tracks and nodes that stay unregistered are left out: absent evidence is no registration."""
    params = params or RegistrationParams()
    grouped = group_tracks(tracks)
    if not grouped or not nodes:
        return []
    series = {k: _track_series(v) for k, v in grouped.items()}
    node_series = {n: _node_series(*tx) for n, tx in nodes.items()}
    grid = _grid([s.t_s for s, _ in series.values()], params.grid_s, params.max_gap_s)
    cams = {k: _Sampled(*s.at(grid, params.max_gap_s), sigma) for k, (s, sigma) in series.items()}
    locs = {n: _Sampled(*s.at(grid, params.max_gap_s)) for n, s in node_series.items()}
    candidates = [
        c
        for k in cams
        for n in locs
        if (c := _candidate(k, n, cams[k], locs[n], grid, params)) is not None
    ]
    judged = [(c, _rival_p(c, cams, locs, params)) for c in candidates]
    kept = [(c, p) for c, p in judged if p < params.beta]
    return [_registration(c, p, grid, params) for c, p in _one_to_one(kept, cams, params.alpha)]


def _grid(times: list[np.ndarray], step_s: float, max_gap_s: float) -> np.ndarray:
    """Times on multiples of `step_s` covering every track where it is seen: a gap of more
    than `max_gap_s` in a track (where it is valid nowhere) holds none, so that a clock jump
    of 1e12 s costs nothing. The points kept are those of the whole span's grid."""
    first = np.ceil(min(float(t[0]) for t in times) / step_s)
    last = np.floor(max(float(t[-1]) for t in times) / step_s)
    pieces = []
    for t in times:
        cut = np.flatnonzero(np.diff(t) > max_gap_s)
        for lo, hi in zip(t[np.r_[0, cut + 1]], t[np.r_[cut, len(t) - 1]], strict=True):
            a = max(first, np.ceil(float(lo) / step_s) - 1)
            b = min(last, np.floor(float(hi) / step_s) + 1)
            if a <= b:
                pieces.append(np.arange(a, b + 1))
    if not pieces:
        return np.zeros(0)
    return np.unique(np.concatenate(pieces)) * step_s


def _sigma(cam: _Sampled, params: RegistrationParams) -> float:
    return float(np.hypot(params.node_sigma_m, cam.sigma_m))


def _candidate(
    key: TrackKey,
    node: str,
    cam: _Sampled,
    loc: _Sampled,
    grid: np.ndarray,
    params: RegistrationParams,
) -> _Candidate | None:
    """The pair if it overlaps long enough, is consistent and the track's motion tells."""
    mask = cam.valid & loc.valid
    if mask.sum() * params.grid_s < params.min_overlap_s:
        return None
    sigma = _sigma(cam, params)
    fit = fit_pair(cam.xy[mask], loc.xy[mask], sigma)
    if fit.p_value < params.alpha:
        return None
    if motion_p_value(cam.xy[mask], grid[mask], sigma) >= params.beta_motion:
        return None
    return _Candidate(key, node, mask, fit)


def _rival_p(
    c: _Candidate,
    cams: Mapping[TrackKey, _Sampled],
    locs: Mapping[str, _Sampled],
    params: RegistrationParams,
) -> float:
    """The largest p-value of any rival: another node for this track, another person's
    track for this node, each at the pair's yaw over the samples it shares with the pair."""
    cam, best = cams[c.track], 0.0
    sigma = _sigma(cam, params)
    for node, loc in locs.items():
        mask = c.mask & loc.valid
        if node != c.node and mask.sum() >= params.min_rival_samples:
            best = max(best, fit_pair(cam.xy[mask], loc.xy[mask], sigma, c.fit.yaw_rad).p_value)
    loc = locs[c.node]
    for key, other in cams.items():
        mask = c.mask & other.valid
        if key == c.track or mask.sum() < params.min_rival_samples:
            continue
        if _apart(cam, other, mask, params.together_m) or _same_person(
            cam, other, mask, params.alpha
        ):
            continue
        fit = fit_pair(other.xy[mask], loc.xy[mask], _sigma(other, params), c.fit.yaw_rad)
        best = max(best, fit.p_value)
    return best


def _apart(a: _Sampled, b: _Sampled, mask: np.ndarray, together_m: float) -> bool:
    """Two tracks never within `together_m` of each other while both are seen."""
    return bool(np.min(np.linalg.norm(a.xy[mask] - b.xy[mask], axis=1)) > together_m)


def _same_person(a: _Sampled, b: _Sampled, mask: np.ndarray, alpha: float) -> bool:
    """Two tracks within their cameras' noise of each other in the world frame throughout
    (one person seen twice: no two bodies are that close for long)."""
    stat = float(np.sum((a.xy[mask] - b.xy[mask]) ** 2)) / (a.sigma_m**2 + b.sigma_m**2)
    return float(chi2.sf(stat, 2 * int(mask.sum()))) >= alpha


def _one_to_one(
    kept: list[tuple[_Candidate, float]], cams: Mapping[TrackKey, _Sampled], alpha: float
) -> list[tuple[_Candidate, float]]:
    """Drop every pair that shares its track with another node, or its node with another
    person's track at the same time."""
    clash: set[int] = set()
    for (i, (a, _)), (j, (b, _)) in combinations(enumerate(kept), 2):
        same_track = a.track == b.track
        at_once = a.node == b.node and bool(np.any(a.mask & b.mask))
        if at_once and _same_person(cams[a.track], cams[b.track], a.mask & b.mask, alpha):
            at_once = False
        if same_track or at_once:
            clash |= {i, j}
    return [pair for i, pair in enumerate(kept) if i not in clash]


def _registration(
    c: _Candidate, rival_p: float, grid: np.ndarray, params: RegistrationParams
) -> Registration:
    times = grid[c.mask]
    return Registration(
        c.track[0],
        c.track[1],
        c.node,
        float(times[0]),
        float(times[-1]),
        float(c.mask.sum() * params.grid_s),
        c.fit.score,
        c.fit.p_value,
        rival_p,
        c.fit.yaw_rad,
        (float(c.fit.offset_m[0]), float(c.fit.offset_m[1])),
    )


# ---------------------------------------------------------------------------------------------
# fixes


def virtual_anchor_fixes(
    tracks: Iterable[CameraTrack],
    registrations: Iterable[Registration],
    period_s: float = 1.0,
    sigma_m: float | None = None,
) -> list[Fix]:
    """`fix` records (world frame) of each registered node along its whole camera track, at
    most one every `period_s`, with the camera's sigma (the record's, else `sigma_m`, else
    `CAMERA_SIGMA_M`); `extra` names the camera and track. In time order."""
    grouped = group_tracks(tracks)
    fixes: list[Fix] = []
    for reg in registrations:
        records = grouped.get((reg.camera, reg.track), [])
        fixes += [_fix(r, reg.node, sigma_m) for r in _thinned(records, period_s)]
    return sorted(fixes, key=lambda f: f.t)


def _thinned(records: list[CameraTrack], period_s: float) -> list[CameraTrack]:
    out: list[CameraTrack] = []
    for r in records:
        if not out or r.t - out[-1].t >= period_s - 1e-9:
            out.append(r)
    return out


def _fix(r: CameraTrack, node: str, sigma_m: float | None) -> Fix:
    sigma = r.sigma or sigma_m or CAMERA_SIGMA_M
    return Fix(r.t, node, r.xyz, sigma, {"source": "camera", "camera": r.camera, "track": r.track})


__all__ = [
    "PairFit",
    "Registration",
    "RegistrationParams",
    "fit_pair",
    "group_tracks",
    "motion_p_value",
    "node_trajectories",
    "register_tracks",
    "virtual_anchor_fixes",
]
