"""Locate3D's small scenario (§4) as a simulator: nodes in a 6 m x 8 m room at heights from
0.3 m to 2.5 m, each facing into the room (the room's middle within its antenna's field of
view, at an unknown yaw) with a few degrees of roll and pitch, three of them anchors. Every
node ranges every other (σ 0.1 m, the paper's UWB) and, where the other is inside its
antenna's ±60° field of view, measures its azimuth and elevation in its own body frame
(σ 4°); outside the field of view the record has no angles. Each node's IMU reports its
roll and pitch (σ 1°), never its yaw.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.peer import angles_of
from fgloc.measurements import Anchor, Attitude, Candidate, Peer, Record, Truth

ROOM = (6.0, 8.0, 0.3, 2.5)  # x, y extents; z from, to
FOV_RAD = np.deg2rad(60.0)


@dataclass
class Locate3dOutput:
    records: list[Record]
    truth: list[Truth]
    poses: dict[str, gtsam.Pose3]
    anchors: list[str]
    candidates: list[Candidate] = field(default_factory=list)


MEDIUM = (200.0, 200.0, 50.0)
MEDIUM_REACH_M = 30.0
NLOS_SHARE = 0.1  # of the medium scenario's links: a range longer by an exponential excess
NLOS_MEAN_M = 0.5


def medium_scenario(
    seed: int = 1,
    n_nodes: int = 1000,
    n_anchors: int = 4,
    sigma_range_m: float = 0.1,
    sigma_angle_rad: float = float(np.deg2rad(4.0)),
    tilt_rad: float = float(np.deg2rad(3.0)),
    sigma_tilt_rad: float = float(np.deg2rad(1.0)),
    reach_m: float = MEDIUM_REACH_M,
) -> Locate3dOutput:
    """Locate3D's medium scenario: `n_nodes` in 200 m x 200 m x 50 m at random yaws, the
    first `n_anchors` of them anchors; every pair within 30 m is a feasible link (a
    `candidate` with a rough range, whether it is LOS and whether both ends see each other),
    a tenth of them NLOS. The log holds every feasible link measured both ways."""
    rng = np.random.default_rng(seed)
    x, y, z = MEDIUM
    poses = {
        f"n{k + 1}": gtsam.Pose3(
            gtsam.Rot3.Ypr(
                rng.uniform(-np.pi, np.pi), rng.normal(0, tilt_rad), rng.normal(0, tilt_rad)
            ),
            np.array([rng.uniform(0, x), rng.uniform(0, y), rng.uniform(0, z)]),
        )
        for k in range(n_nodes)
    }
    anchors = list(poses)[:n_anchors]
    names = list(poses)
    where = np.array([poses[n].translation() for n in names])
    records: list[Record] = [Anchor(a, _xyz(poses[a].translation())) for a in anchors]
    candidates: list[Candidate] = []
    for i in range(len(names)):
        near = np.flatnonzero(np.linalg.norm(where[i + 1 :] - where[i], axis=1) <= reach_m)
        for j in near + i + 1:
            a, b = names[i], names[int(j)]
            nlos = bool(rng.random() < NLOS_SHARE)
            excess = float(rng.exponential(NLOS_MEAN_M)) if nlos else 0.0
            ab = _peer(poses[a], poses[b], a, b, excess, sigma_range_m, sigma_angle_rad, rng)
            ba = _peer(poses[b], poses[a], b, a, excess, sigma_range_m, sigma_angle_rad, rng)
            records += [ab, ba]
            d = float(np.linalg.norm(where[i] - where[int(j)]))
            rough = float(d * np.exp(rng.normal(0, 0.2)))  # a range from signal strength
            mutual = ab.azimuth is not None and ba.azimuth is not None
            candidates.append(Candidate(a, b, round(rough, 2), not nlos, mutual))
    records += _attitudes(poses, sigma_tilt_rad, rng)
    truth = [
        Truth(0.0, n, _xyz(p.translation()), float(p.rotation().yaw())) for n, p in poses.items()
    ]
    return Locate3dOutput(records, truth, poses, anchors, candidates)


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _peer(
    pa: gtsam.Pose3,
    pb: gtsam.Pose3,
    a: str,
    b: str,
    excess_m: float,
    sigma_range_m: float,
    sigma_angle_rad: float,
    rng: np.random.Generator,
) -> Peer:
    """a's measurement of b: range (with an NLOS excess), angles where b is in a's view."""
    d = pb.translation() - pa.translation()
    body = pa.rotation().unrotate(d)
    measured = float(np.linalg.norm(d) + excess_m + rng.normal(0, sigma_range_m))
    az: float | None = None
    el: float | None = None
    if np.arccos(np.clip(body[0] / np.linalg.norm(body), -1, 1)) <= FOV_RAD:
        az, el = angles_of(body)
        az += float(rng.normal(0, sigma_angle_rad))
        el += float(rng.normal(0, sigma_angle_rad))
    return Peer(0.0, a, b, measured, az, el, sigma_range_m, sigma_angle_rad)


def _attitudes(
    poses: dict[str, gtsam.Pose3], sigma_tilt_rad: float, rng: np.random.Generator
) -> list[Record]:
    """Each node's IMU: its tilt, to `sigma_tilt_rad`."""
    out: list[Record] = []
    for n, p in poses.items():
        roll, pitch = p.rotation().roll(), p.rotation().pitch()
        out.append(
            Attitude(
                0.0,
                n,
                float(roll + rng.normal(0, sigma_tilt_rad)),
                float(pitch + rng.normal(0, sigma_tilt_rad)),
                None,
                sigma_tilt_rad,
            )
        )
    return out


def small_scenario(
    seed: int = 1,
    n_nodes: int = 10,
    n_anchors: int = 3,
    sigma_range_m: float = 0.1,
    sigma_angle_rad: float = float(np.deg2rad(4.0)),
    tilt_rad: float = float(np.deg2rad(3.0)),
    sigma_tilt_rad: float = float(np.deg2rad(1.0)),
) -> Locate3dOutput:
    rng = np.random.default_rng(seed)
    x, y, z0, z1 = ROOM
    poses = {}
    for k in range(n_nodes):
        where = np.array([rng.uniform(0, x), rng.uniform(0, y), rng.uniform(z0, z1)])
        # facing into the room, within the antenna's field of view of its middle
        facing = np.arctan2(y / 2 - where[1], x / 2 - where[0]) + rng.uniform(-FOV_RAD, FOV_RAD)
        turn = gtsam.Rot3.Ypr(facing, rng.normal(0, tilt_rad), rng.normal(0, tilt_rad))
        poses[f"n{k + 1}"] = gtsam.Pose3(turn, where)
    anchors = list(poses)[:n_anchors]
    records: list[Record] = [Anchor(a, _xyz(poses[a].translation())) for a in anchors]
    for a, pa in poses.items():
        for b, pb in poses.items():
            if a != b:
                records.append(_peer(pa, pb, a, b, 0.0, sigma_range_m, sigma_angle_rad, rng))
    records += _attitudes(poses, sigma_tilt_rad, rng)
    truth = [
        Truth(0.0, n, _xyz(p.translation()), float(p.rotation().yaw())) for n, p in poses.items()
    ]
    return Locate3dOutput(records, truth, poses, anchors)
