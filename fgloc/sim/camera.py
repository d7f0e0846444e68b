"""People walking past infrastructure cameras, some carrying nodes (Locate3D §3.2, Fig. 12).

People walk random waypoints with pauses (a new speed on every leg, corners rounded over
about a second) in a region `walk_margin_m` larger than the cameras' view on every side, so
they come and go. A lockstep pair is a node carrier with a node-less companion 0.6 m to their
left. Each camera sees the people inside its view rectangle at `camera_rate_hz` with white
noise of `camera_sigma_m` per axis, loses them for 0.5-4 s at random (occlusions) and starts
a new track on every reappearance, with IDs counted up per camera and unrelated to people or
nodes. The UWB estimator's node trajectories run the whole time at `node_rate_hz`, with an
error of `node_sigma_m` per horizontal axis (half that in height) correlated over
`node_corr_s` (a first-order Gauss-Markov process, as a tracking filter's error is), in the
world frame or, with `local_frame`, in a frame at a random yaw and offset (a network without
anchors). Deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.core.records import CameraTrack, Estimate, Truth, vec3
from fgloc.io.logformat import write_log

Rect = tuple[float, float, float, float]  # x_min, y_min, x_max, y_max (world, m)
Series = tuple[np.ndarray, np.ndarray]  # times (N,) s and positions (N, 3) m
COMPANION_LEFT_M = 0.6


@dataclass(frozen=True)
class CameraScenario:
    seed: int = 1
    duration_s: float = 180.0
    people: int = 12
    with_node: int = 6
    lockstep_pairs: int = 1  # each: a node carrier and a node-less companion (both counted)
    views: tuple[Rect, ...] = ((0.0, 0.0, 20.0, 15.0),)  # one rectangle a camera
    walk_margin_m: float = 5.0
    camera_rate_hz: float = 10.0
    camera_sigma_m: float = 0.08
    occlusions_per_s: float = 1 / 25
    node_rate_hz: float = 4.0
    node_sigma_m: float = 0.3
    node_corr_s: float = 1.5
    local_frame: bool = False
    head_z_m: float = 1.7


@dataclass(frozen=True)
class CameraSim:
    """A simulated run: the camera records, the node trajectories the UWB estimator gives
    (local frame = `local_yaw_rad` about z and `local_p_world` after the world), the truth of
    every person (world frame, camera rate) and the labels no real log has."""

    scenario: CameraScenario
    tracks: list[CameraTrack]
    nodes: dict[str, Series]
    truth: dict[str, Series]
    node_of: dict[str, str]  # person -> node ID, for the people who carry one
    person_of: dict[tuple[str, str], str]  # (camera, track) -> person
    local_yaw_rad: float = 0.0
    local_p_world: tuple[float, float, float] = (0.0, 0.0, 0.0)
    extra: dict[str, str] = field(default_factory=dict)


def simulate_camera(sc: CameraScenario) -> CameraSim:
    _check(sc)
    # one stream each for the walks, the frame, the node errors and the cameras: the same
    # seed gives the same people and tracks in the world and a local frame, at any noise
    walk_rng, frame_rng, node_rng, camera_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(sc.seed).spawn(4)
    )
    t_s = np.arange(0.0, sc.duration_s, 1.0 / sc.camera_rate_hz)
    walks = _people(walk_rng, sc, t_s)
    carriers = _carriers(walk_rng, sc, list(walks))
    node_of = {person: f"n{k + 1}" for k, person in enumerate(carriers)}
    yaw, offset = _local_frame(frame_rng, sc.local_frame)
    nodes = {
        node: _node_trajectory(node_rng, sc, t_s, walks[person], yaw, offset)
        for person, node in node_of.items()
    }
    tracks, person_of = _camera_tracks(camera_rng, sc, t_s, walks)
    truth = {p: (t_s, _lift(xy, sc.head_z_m)) for p, xy in walks.items()}
    return CameraSim(sc, tracks, nodes, truth, node_of, person_of, yaw, vec3(offset))


def _check(sc: CameraScenario) -> None:
    pairs = sc.lockstep_pairs
    if pairs < 0 or sc.people < 2 * pairs:
        raise ConfigError(f"{sc.people} people cannot make {pairs} lockstep pair(s)")
    if not pairs <= sc.with_node <= sc.people - pairs:
        raise ConfigError(
            f"{sc.with_node} nodes: each of the {pairs} pair(s) has one, and no companion does"
        )
    if sc.duration_s <= 0 or not sc.views:
        raise ConfigError("a camera scenario needs a positive duration and at least one view")


def _people(rng: np.random.Generator, sc: CameraScenario, t_s: np.ndarray) -> dict[str, np.ndarray]:
    """Horizontal walks (N, 2) by person: lockstep pairs first (leader, companion)."""
    region = _walk_region(sc)
    walks: dict[str, np.ndarray] = {}
    for _ in range(sc.lockstep_pairs):
        leader = random_waypoint_walk(rng, region, t_s)
        walks[f"p{len(walks) + 1}"] = leader
        walks[f"p{len(walks) + 1}"] = companion_walk(leader, t_s, COMPANION_LEFT_M)
    while len(walks) < sc.people:
        walks[f"p{len(walks) + 1}"] = random_waypoint_walk(rng, region, t_s)
    return walks


def _carriers(rng: np.random.Generator, sc: CameraScenario, names: list[str]) -> list[str]:
    """Who carries a node: every pair's leader, then others at random, `with_node` in all."""
    leaders = names[0 : 2 * sc.lockstep_pairs : 2]
    companions = set(names[1 : 2 * sc.lockstep_pairs : 2])
    others = [n for n in names if n not in companions and n not in leaders]
    picked = list(rng.permutation(others)[: max(0, sc.with_node - len(leaders))])
    return leaders + [str(p) for p in picked]


def _walk_region(sc: CameraScenario) -> Rect:
    views = np.array(sc.views)
    m = sc.walk_margin_m
    return (
        float(views[:, 0].min() - m),
        float(views[:, 1].min() - m),
        float(views[:, 2].max() + m),
        float(views[:, 3].max() + m),
    )


def random_waypoint_walk(rng: np.random.Generator, region: Rect, t_s: np.ndarray) -> np.ndarray:
    """World xy (N, 2) at `t_s` of a walk between random waypoints in `region`: 0.5-1.6 m/s
    a leg, a pause of 1-10 s after half the legs, corners rounded over about a second."""
    x0, y0, x1, y1 = region
    here = rng.uniform((x0, y0), (x1, y1))
    knots_t, knots_p = [0.0], [here]
    while knots_t[-1] < t_s[-1]:
        there = rng.uniform((x0, y0), (x1, y1))
        knots_t.append(knots_t[-1] + float(np.linalg.norm(there - here)) / rng.uniform(0.5, 1.6))
        knots_p.append(there)
        if rng.random() < 0.5:
            knots_t.append(knots_t[-1] + rng.uniform(1.0, 10.0))
            knots_p.append(there)
        here = there
    p = np.array(knots_p)
    xy = np.column_stack([np.interp(t_s, knots_t, p[:, k]) for k in range(2)])
    return _round_corners(xy, t_s)


def _round_corners(xy: np.ndarray, t_s: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 1.0
    n = max(1, round(window_s / dt))
    padded = np.pad(xy, ((n, n), (0, 0)), mode="edge")
    kernel = np.ones(2 * n + 1) / (2 * n + 1)
    return np.column_stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)])


def companion_walk(leader_xy: np.ndarray, t_s: np.ndarray, left_m: float) -> np.ndarray:
    """Someone walking at the leader's side, `left_m` to the left of the leader's heading
    (the last heading while the leader stands)."""
    velocity = np.gradient(leader_xy, t_s, axis=0)
    heading = np.zeros(len(t_s))
    last = 0.0
    for i, v in enumerate(velocity):
        last = float(np.arctan2(v[1], v[0])) if np.hypot(*v) > 0.2 else last
        heading[i] = last
    left = np.column_stack([-np.sin(heading), np.cos(heading)])
    return leader_xy + left_m * left


def _local_frame(rng: np.random.Generator, local: bool) -> tuple[float, np.ndarray]:
    if not local:
        return 0.0, np.zeros(3)
    yaw = float(rng.uniform(-np.pi, np.pi))
    return yaw, np.array([*rng.uniform(-50.0, 50.0, 2), rng.uniform(-1.0, 1.0)])


def _node_trajectory(
    rng: np.random.Generator,
    sc: CameraScenario,
    t_s: np.ndarray,
    world_xy: np.ndarray,
    yaw: float,
    local_p_world: np.ndarray,
) -> Series:
    t_node = np.arange(0.0, sc.duration_s, 1.0 / sc.node_rate_hz)
    xy = np.column_stack([np.interp(t_node, t_s, world_xy[:, k]) for k in range(2)])
    world = _lift(xy, sc.head_z_m)
    sigma = np.array([sc.node_sigma_m, sc.node_sigma_m, sc.node_sigma_m / 2])
    noisy = world + gauss_markov(rng, len(t_node), 1.0 / sc.node_rate_hz, sc.node_corr_s) * sigma
    return t_node, noisy @ _rot_z(yaw).T + local_p_world


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, corr_s: float) -> np.ndarray:
    """(n, 3) samples of a unit-variance first-order Gauss-Markov process, step `dt_s`."""
    rho = float(np.exp(-dt_s / corr_s))
    white = rng.normal(size=(n, 3))
    out = np.empty((n, 3))
    out[0] = white[0]
    for i in range(1, n):
        out[i] = rho * out[i - 1] + np.sqrt(1 - rho * rho) * white[i]
    return out


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _lift(xy: np.ndarray, z: float) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), z)])


def _camera_tracks(
    rng: np.random.Generator, sc: CameraScenario, t_s: np.ndarray, walks: dict[str, np.ndarray]
) -> tuple[list[CameraTrack], dict[tuple[str, str], str]]:
    records: list[CameraTrack] = []
    person_of: dict[tuple[str, str], str] = {}
    for c, view in enumerate(sc.views):
        camera = f"cam{c + 1}"
        runs = [
            (start, stop, person)
            for person, xy in walks.items()
            for start, stop in _visible_runs(rng, sc, t_s, xy, view)
        ]
        for number, (start, stop, person) in enumerate(sorted(runs), start=1):
            track = str(number)
            person_of[(camera, track)] = person
            records += _detections(
                rng, sc, camera, track, t_s[start:stop], walks[person][start:stop]
            )
    records.sort(key=lambda r: r.t)
    return records, person_of


def _visible_runs(
    rng: np.random.Generator, sc: CameraScenario, t_s: np.ndarray, xy: np.ndarray, view: Rect
) -> list[tuple[int, int]]:
    """Index ranges [start, stop) in which a camera sees a person: in view and not occluded."""
    seen = (xy[:, 0] >= view[0]) & (xy[:, 1] >= view[1]) & (xy[:, 0] <= view[2])
    seen &= xy[:, 1] <= view[3]
    for start in rng.uniform(0, sc.duration_s, rng.poisson(sc.occlusions_per_s * sc.duration_s)):
        seen &= ~((t_s >= start) & (t_s < start + rng.uniform(0.5, 4.0)))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], seen.astype(int), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a > 1]


def _detections(
    rng: np.random.Generator,
    sc: CameraScenario,
    camera: str,
    track: str,
    t_s: np.ndarray,
    xy: np.ndarray,
) -> list[CameraTrack]:
    world = _lift(xy, sc.head_z_m) + rng.normal(0, sc.camera_sigma_m, (len(t_s), 3))
    sigma = sc.camera_sigma_m
    return [
        CameraTrack(round(float(t), 3), camera, track, vec3(np.round(p, 4)), sigma)
        for t, p in zip(t_s, world, strict=True)
    ]


def write_camera_sim(sim: CameraSim, out_dir: Path) -> tuple[Path, Path, Path]:
    """`log.jsonl` (camera_track records), `nodes.jsonl` (the node trajectories as `estimate`
    records, as the UWB estimator writes them) and `truth.jsonl` (every person: a carrier
    under its node ID, the others under their person ID with group `no-node`)."""
    from fgloc.io.names import CAMERA_SIMULATION
    from fgloc.io.outputs import own_files

    paths = (out_dir / "log.jsonl", out_dir / "nodes.jsonl", out_dir / "truth.jsonl")
    estimates = sorted(_estimates(sim.nodes), key=_time_of)
    truth = sorted(_truth_records(sim), key=_time_of)
    with own_files(out_dir, CAMERA_SIMULATION):  # fgloc's earlier ones replaced, no others
        write_log(paths[0], sim.tracks)
        write_log(paths[1], estimates)
        write_log(paths[2], truth)
    return paths


def _time_of(record: Estimate | Truth) -> float:
    return record.t


def _estimates(nodes: dict[str, Series]) -> list[Estimate]:
    return [
        Estimate(round(float(t), 3), node, vec3(np.round(p, 4)))
        for node, (t_s, xyz) in nodes.items()
        for t, p in zip(t_s, xyz, strict=True)
    ]


def _truth_records(sim: CameraSim) -> list[Truth]:
    out = []
    for person, (t_s, xyz) in sim.truth.items():
        node = sim.node_of.get(person)
        group = "node" if node else "no-node"
        step = max(1, round(sim.scenario.camera_rate_hz))  # one a second
        out += [
            Truth(round(float(t), 3), node or person, vec3(np.round(p, 4)), group=group)
            for t, p in zip(t_s[::step], xyz[::step], strict=True)
        ]
    return out
