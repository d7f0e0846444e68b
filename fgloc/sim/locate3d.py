"""Locate3D's small scenario (§4) as a simulator: nodes in a 6 m x 8 m room at heights from
0.3 m to 2.5 m, each facing into the room (the room's middle within its antenna's field of
view, at an unknown yaw) with a few degrees of roll and pitch, three of them anchors. Every
node ranges every other (σ 0.1 m, the paper's UWB) and, where the other is inside its
antenna's ±60° field of view, measures its azimuth and elevation in its own body frame
(σ 4°); outside the field of view the record has no angles. Each node's IMU reports its
roll and pitch (σ 1°), never its yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.peer import angles_of
from fgloc.measurements import Anchor, Attitude, Peer, Record, Truth

ROOM = (6.0, 8.0, 0.3, 2.5)  # x, y extents; z from, to
FOV_RAD = np.deg2rad(60.0)


@dataclass
class Locate3dOutput:
    records: list[Record]
    truth: list[Truth]
    poses: dict[str, gtsam.Pose3]
    anchors: list[str]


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
    records: list[Record] = [Anchor(a, tuple(poses[a].translation())) for a in anchors]
    for a, pa in poses.items():
        for b, pb in poses.items():
            if a == b:
                continue
            d = pb.translation() - pa.translation()
            body = pa.rotation().unrotate(d)
            measured = float(np.linalg.norm(d) + rng.normal(0, sigma_range_m))
            off_axis = np.arccos(np.clip(body[0] / np.linalg.norm(body), -1, 1))
            az: float | None = None
            el: float | None = None
            if off_axis <= FOV_RAD:
                az, el = angles_of(body)
                az += float(rng.normal(0, sigma_angle_rad))
                el += float(rng.normal(0, sigma_angle_rad))
            records.append(Peer(0.0, a, b, measured, az, el, sigma_range_m, sigma_angle_rad))
    for n, p in poses.items():  # each node's IMU: its tilt, to a degree
        roll, pitch = p.rotation().roll(), p.rotation().pitch()
        records.append(
            Attitude(
                0.0,
                n,
                float(roll + rng.normal(0, sigma_tilt_rad)),
                float(pitch + rng.normal(0, sigma_tilt_rad)),
                None,
                sigma_tilt_rad,
            )
        )
    truth = [
        Truth(0.0, n, tuple(p.translation()), float(p.rotation().yaw())) for n, p in poses.items()
    ]
    return Locate3dOutput(records, truth, poses, anchors)
