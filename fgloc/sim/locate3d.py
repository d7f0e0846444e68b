"""Locate3D's scenarios (§4) as a simulator: peers at unknown yaws measuring each other's
range and angle of arrival in their own body frames.

- small: 10 nodes in a 6 m x 8 m room at heights from 0.3 m to 2.5 m, each facing into the
  room (its middle inside the antenna's field of view) with a few degrees of roll and pitch,
  three of them anchors; every node ranges every other once a second, and three of them
  walk (their heading turns with their path, the device held facing ahead).
- medium: 1,000 nodes in 200 m x 200 m x 50 m at random yaws, 4 of them anchors (4-20),
  reach 30 m.
- city: 30,000 nodes in 3800 m x 3800 m x 200 m, 15 anchors, reach 150 m (a node every
  22 m or so: at 100 m, too few links have angles both ways to tie the network together).

In the medium and city scenarios every pair within reach is a feasible link: a `candidate`
with a rough range from signal strength (log-normal, 20 %), whether it is line of sight and
whether both ends see each other inside their ±60° fields of view. `measure(links)` is what
the network then measures on the links a plan chose, both ways.

A measurement: range = distance + NLOS excess (on a share of the links, exponential) +
Gaussian noise (the radio profile's σ at that distance); angles where the other end is
inside the field of view, with the profile's angle noise, and now and then a wrong peak (a
reflection: any direction inside the view). Each node's IMU reports its roll and pitch
(σ 1°), never its yaw. Noise profiles share the names of fgloc's radio profiles (clean,
typical, harsh).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Attitude, Candidate, Peer, Record, Truth
from fgloc.world.radio import radio_profile

FOV_RAD = np.deg2rad(60.0)
ROOM = (6.0, 8.0, 0.3, 2.5)  # x, y extents; z from, to
ROUGH_RANGE_SPREAD = 0.2  # log-normal, of a range estimated from signal strength
TILT_RAD = np.deg2rad(3.0)
SIGMA_TILT_RAD = np.deg2rad(1.0)
ROUND_GAP_S = 0.5  # a plan's next round of measurements, within the same 1 s epoch


@dataclass(frozen=True)
class PeerProfile:
    """How noisy a peer measurement is: ranges as the radio profile of the same name says
    (σ at the link's distance), on `nlos_share` of the links an exponential excess of mean
    `nlos_mean_m`; angles with σ `sigma_angle_rad`, a wrong peak with `wrong_angle_prob`."""

    name: str
    sigma_angle_rad: float
    nlos_share: float
    nlos_mean_m: float
    wrong_angle_prob: float

    def sigma_range_at(self, dist_m: np.ndarray) -> np.ndarray:
        radio = radio_profile(self.name)
        return radio.sigma_base_m + radio.sigma_per_m * np.minimum(dist_m, 40.0)

    @property
    def sigma_range_m(self) -> float:
        """What a device reports (the radio profile's nominal σ)."""
        return radio_profile(self.name).sigma_m


PEER_PROFILES = {
    "clean": PeerProfile("clean", float(np.deg2rad(3.0)), 0.05, 0.3, 0.0),
    "typical": PeerProfile("typical", float(np.deg2rad(4.0)), 0.1, 0.5, 0.01),
    "harsh": PeerProfile("harsh", float(np.deg2rad(5.0)), 0.2, 1.0, 0.03),
}


def peer_profile(name: str) -> PeerProfile:
    if name not in PEER_PROFILES:
        raise ConfigError(f"unknown noise profile '{name}': use one of {', '.join(PEER_PROFILES)}")
    return PEER_PROFILES[name]


@dataclass(frozen=True)
class Layout:
    """Where a scenario's nodes are: a box, how many, how many anchors, how far they reach."""

    name: str
    box_m: tuple[float, float, float]
    nodes: int
    anchors: int
    reach_m: float


LAYOUTS = {
    "medium": Layout("medium", (200.0, 200.0, 50.0), 1000, 4, 30.0),
    "city": Layout("city", (3800.0, 3800.0, 200.0), 30000, 15, 150.0),
}
SCENARIOS = ("small", *LAYOUTS)


@dataclass
class NetworkScenario:
    """A static network: every node's pose, the anchors, the feasible links (index pairs
    into `names`, each with its NLOS excess) and the noise to measure them with."""

    names: list[str]
    where: np.ndarray  # (n, 3) world positions, m
    turn: np.ndarray  # (n, 3, 3) body-to-world rotations
    anchors: list[str]
    pairs: np.ndarray  # (m, 2) feasible links
    excess_m: np.ndarray  # (m,) NLOS excess of each feasible link, 0 where LOS
    profile: PeerProfile
    seed: int
    t: float = 0.0
    index: dict[str, int] = field(default_factory=dict)
    rough_spread: float = ROUGH_RANGE_SPREAD  # log-normal σ of the candidates' rough ranges

    def __post_init__(self) -> None:
        self.index = {n: i for i, n in enumerate(self.names)}

    @property
    def poses(self) -> dict[str, gtsam.Pose3]:
        return {
            n: gtsam.Pose3(gtsam.Rot3(self.turn[i]), self.where[i])
            for i, n in enumerate(self.names)
        }

    def candidates(self) -> list[Candidate]:
        """Every feasible link with its rough range, LOS flag and whether both ends see
        each other."""
        rng = np.random.default_rng([self.seed, 1])
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        dist = np.linalg.norm(self.where[j] - self.where[i], axis=1)
        rough = dist * np.exp(rng.normal(0.0, self.rough_spread, len(dist)))
        mutual = self._in_view(i, j) & self._in_view(j, i)
        return [
            Candidate(self.names[a], self.names[b], round(float(r), 2), bool(e == 0.0), bool(m))
            for a, b, r, e, m in zip(i, j, rough, self.excess_m, mutual, strict=True)
        ]

    def measure(self, links: Iterable[tuple[str, str]] | None = None) -> list[Peer]:
        """Both ends' measurements of each link (all feasible links by default)."""
        rows = self._rows(links)
        i, j = self.pairs[rows, 0], self.pairs[rows, 1]
        rng = np.random.default_rng([self.seed, 2, int(self.t * 1000)])
        both_i = np.concatenate([i, j])
        both_j = np.concatenate([j, i])
        excess = np.concatenate([self.excess_m[rows]] * 2)
        return _peers(self, both_i, both_j, excess, rng)

    def attitudes(self) -> list[Record]:
        """Each node's IMU: its roll and pitch, to σ 1°."""
        rng = np.random.default_rng([self.seed, 3, int(self.t * 1000)])
        out: list[Record] = []
        for k, n in enumerate(self.names):
            rot = gtsam.Rot3(self.turn[k])
            roll, pitch = (
                rot.roll() + rng.normal(0, SIGMA_TILT_RAD),
                rot.pitch() + rng.normal(0, SIGMA_TILT_RAD),
            )
            out.append(Attitude(self.t, n, float(roll), float(pitch), None, SIGMA_TILT_RAD))
        return out

    def records(self, links: Iterable[tuple[str, str]] | None = None) -> list[Record]:
        """Anchors, attitudes and the measured links: a log."""
        anchors: list[Record] = [Anchor(a, _xyz(self.where[self.index[a]])) for a in self.anchors]
        return anchors + self.attitudes() + list(self.measure(links))

    def truth(self) -> list[Truth]:
        poses = self.poses
        return [
            Truth(self.t, n, _xyz(p.translation()), float(p.rotation().yaw()))
            for n, p in poses.items()
        ]

    def later_round(self) -> NetworkScenario:
        """The same network `ROUND_GAP_S` later: a next round of measurements (fresh noise)
        within the epoch of this one."""
        return replace(self, t=self.t + ROUND_GAP_S)

    def moved(self, step_m: float, dt_s: float = 1.0) -> NetworkScenario:
        """The same network a moment later: every node but the anchors a random step away
        (up to `step_m`), its heading turned by up to 10°; the links stay those in reach."""
        rng = np.random.default_rng([self.seed, 4, int(self.t * 1000)])
        where = self.where.copy()
        turn = self.turn.copy()
        moving = np.array([n not in set(self.anchors) for n in self.names])
        step = rng.uniform(-1, 1, (len(where), 3)) * np.array([1.0, 1.0, 0.2])
        where[moving] += step_m * step[moving] / np.sqrt(3)
        for k in np.flatnonzero(moving):
            turn[k] = gtsam.Rot3.Yaw(float(rng.uniform(-0.17, 0.17))).matrix() @ turn[k]
        return replace(self, where=where, turn=turn, t=self.t + dt_s)

    def _rows(self, links: Iterable[tuple[str, str]] | None) -> np.ndarray:
        if links is None:
            return np.arange(len(self.pairs))
        lookup = {(int(a), int(b)): k for k, (a, b) in enumerate(self.pairs)}
        rows = []
        for a, b in links:
            u, v = sorted((self.index[a], self.index[b]))
            if (u, v) not in lookup:
                raise ConfigError(f"link {a}-{b} is not a feasible link of this scenario")
            rows.append(lookup[(u, v)])
        return np.array(rows, dtype=int)

    def _in_view(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        body = _body(self, i, j)
        return body[:, 0] / np.linalg.norm(body, axis=1) >= np.cos(FOV_RAD)


def _body(sc: NetworkScenario, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """j's direction and distance in i's body frame."""
    return np.einsum("nki,nk->ni", sc.turn[i], sc.where[j] - sc.where[i])


def _peers(
    sc: NetworkScenario,
    i: np.ndarray,
    j: np.ndarray,
    excess_m: np.ndarray,
    rng: np.random.Generator,
) -> list[Peer]:
    body = _body(sc, i, j)
    dist = np.linalg.norm(body, axis=1)
    measured = dist + excess_m + rng.normal(0.0, 1.0, len(dist)) * sc.profile.sigma_range_at(dist)
    unit = body / dist[:, None]
    seen = unit[:, 0] >= np.cos(FOV_RAD)
    az = np.arctan2(unit[:, 1], unit[:, 0]) + rng.normal(0, sc.profile.sigma_angle_rad, len(dist))
    el = np.arcsin(np.clip(unit[:, 2], -1, 1)) + rng.normal(
        0, sc.profile.sigma_angle_rad, len(dist)
    )
    wrong = rng.random(len(dist)) < sc.profile.wrong_angle_prob
    az[wrong] = rng.uniform(-FOV_RAD, FOV_RAD, int(wrong.sum()))
    el[wrong] = rng.uniform(-FOV_RAD / 2, FOV_RAD / 2, int(wrong.sum()))
    sigma_r, sigma_a = sc.profile.sigma_range_m, sc.profile.sigma_angle_rad
    names = sc.names
    return [
        Peer(
            sc.t,
            names[a],
            names[b],
            float(r),
            float(z) if s else None,
            float(e) if s else None,
            sigma_r,
            sigma_a,
        )
        for a, b, r, z, e, s in zip(i, j, measured, az, el, seen, strict=True)
    ]


def network_scenario(
    layout: str | Layout,
    seed: int = 1,
    profile: str = "typical",
    anchors: int | None = None,
    rough_spread: float = ROUGH_RANGE_SPREAD,
) -> NetworkScenario:
    """The medium or city layout: nodes uniform in the box at random yaws and a few degrees
    of tilt, the first ones anchors, every pair within reach a feasible link (its rough
    range log-normal with σ `rough_spread`)."""
    lay = LAYOUTS[layout] if isinstance(layout, str) else layout
    peer = peer_profile(profile)
    rng = np.random.default_rng(seed)
    where = rng.uniform(0.0, 1.0, (lay.nodes, 3)) * np.array(lay.box_m)
    turn = np.array(
        [
            gtsam.Rot3.Ypr(
                rng.uniform(-np.pi, np.pi), rng.normal(0, TILT_RAD), rng.normal(0, TILT_RAD)
            ).matrix()
            for _ in range(lay.nodes)
        ]
    )
    pairs = np.array(sorted(cKDTree(where).query_pairs(lay.reach_m)), dtype=int).reshape(-1, 2)
    nlos = rng.random(len(pairs)) < peer.nlos_share
    excess = np.where(nlos, rng.exponential(peer.nlos_mean_m, len(pairs)), 0.0)
    names = [f"n{k + 1}" for k in range(lay.nodes)]
    n_anchors = lay.anchors if anchors is None else anchors
    return NetworkScenario(
        names, where, turn, names[:n_anchors], pairs, excess, peer, seed, rough_spread=rough_spread
    )


@dataclass
class Locate3dOutput:
    """The small room over time: its log (every epoch), the truth at each epoch, and the
    poses at the first."""

    records: list[Record]
    truth: list[Truth]
    poses: dict[str, gtsam.Pose3]
    anchors: list[str]
    epochs: list[NetworkScenario] = field(default_factory=list)


def small_scenario(
    seed: int = 1,
    n_nodes: int = 10,
    n_anchors: int = 3,
    profile: str = "typical",
    epochs: int = 1,
    walkers: int = 3,
) -> Locate3dOutput:
    """The room; with `epochs` > 1, one epoch a second and `walkers` nodes walking at about
    0.7 m/s."""
    rng = np.random.default_rng(seed)
    x, y, z0, z1 = ROOM
    where = np.column_stack(
        [rng.uniform(0, x, n_nodes), rng.uniform(0, y, n_nodes), rng.uniform(z0, z1, n_nodes)]
    )
    facing = np.arctan2(y / 2 - where[:, 1], x / 2 - where[:, 0]) + rng.uniform(
        -FOV_RAD, FOV_RAD, n_nodes
    )
    tilts = rng.normal(0, TILT_RAD, (n_nodes, 2))
    names = [f"n{k + 1}" for k in range(n_nodes)]
    everyone = np.array([(a, b) for a in range(n_nodes) for b in range(a + 1, n_nodes)])
    peer = peer_profile(profile)
    walking = list(range(n_anchors, min(n_nodes, n_anchors + walkers))) if epochs > 1 else []
    goals = np.column_stack(
        [rng.uniform(0.5, x - 0.5, n_nodes), rng.uniform(0.5, y - 0.5, n_nodes)]
    )
    scenes = []
    for t in range(epochs):
        turn = np.array(
            [gtsam.Rot3.Ypr(facing[k], tilts[k, 0], tilts[k, 1]).matrix() for k in range(n_nodes)]
        )
        scene = NetworkScenario(
            names,
            where.copy(),
            turn,
            names[:n_anchors],
            everyone,
            np.zeros(len(everyone)),
            peer,
            seed,
            float(t),
        )
        scenes.append(scene)
        for k in walking:  # a step towards the node's goal, facing it; a new goal on arrival
            ahead = goals[k] - where[k, :2]
            if np.linalg.norm(ahead) < 0.7:
                goals[k] = [rng.uniform(0.5, x - 0.5), rng.uniform(0.5, y - 0.5)]
                ahead = goals[k] - where[k, :2]
            where[k, :2] += 0.7 * ahead / np.linalg.norm(ahead)
            facing[k] = float(np.arctan2(ahead[1], ahead[0]))
    records: list[Record] = [Anchor(a, _xyz(where[k])) for k, a in enumerate(names[:n_anchors])]
    truth: list[Truth] = []
    for scene in scenes:
        records += scene.attitudes() + list(scene.measure())
        truth += scene.truth()
    return Locate3dOutput(records, truth, scenes[0].poses, names[:n_anchors], scenes)


def _xyz(v: np.ndarray | Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
