"""The TrackIO testbed (§4.2, §5): its layout and the options of a simulated run.

A 50 m x 50 m office floor (exterior concrete and glass, interior drywall) whose face is at
y = 0; a UAV flies a WAVY or STRAIGHT 30 m path about 10 m outside a face, and four ground
beacons sit at different heights on the corners of a 5 m x 5 m vehicle beside it (one UAV
and one vehicle per face with `uavs`). Node groups: hop1 3 static + 3 walking (LINE,
TRIANGLE, RECT with sharp turns), hop2 2 static + 1 walking (SINU); more nodes of each group
are placed at random when asked, and hop3 nodes (none by default) in an annex north of the
building that only hop2 nodes reach. `scaled_scenario` stacks floors of `NODES_PER_FLOOR`
for the scale benchmarks. The simulation that runs it: `fgloc.sim.trackio`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fgloc.core.records import Region
from fgloc.sim import MAX_DURATION_S, MAX_NODES, MAX_RATE_HZ
from fgloc.sim.trajectories import (
    Polyline,
    Static,
    SweepPath,
    Trajectory,
    rectangle,
    regular_polygon,
    sinusoid_vertices,
)
from fgloc.world.radio import RadioName, RadioProfile, Wall, radio_profile

UAV_ID = "uav"
FLOOR_Z_M = 6.0
HELMET_Z_M = FLOOR_Z_M + 1.6
UAV_Z_M = 8.0
FLOOR_HEIGHT_M = 3.5
NODES_PER_FLOOR = 18  # `scaled_scenario`: twice the testbed's nine on its 50 m x 50 m floor
BUILDING = (0.0, 0.0, 50.0, 50.0)  # x0, y0, x1, y1 of the floor, face at y = 0
# hop3 nodes: an annex north of the building, beyond the hop1 nodes' reach (42 m at most)
# but within the hop2 nodes'
ANNEX_Y_M = (64.0, 76.0)


@dataclass(frozen=True)
class Face:
    """Where one UAV flies (a line 10 m outside a face of the building) and where its ground
    beacons' vehicle stands."""

    name: str
    line: tuple[tuple[float, float], tuple[float, float]]
    vehicle_xy: tuple[float, float]


FACES = (
    Face("south", ((10.0, -10.0), (40.0, -10.0)), (25.0, -22.0)),
    Face("east", ((60.0, 10.0), (60.0, 40.0)), (72.0, 25.0)),
    Face("north", ((40.0, 60.0), (10.0, 60.0)), (25.0, 72.0)),
    Face("west", ((-10.0, 40.0), (-10.0, 10.0)), (-22.0, 25.0)),
)


class TrackioScenario(BaseModel):
    """Options of the simulated testbed; every field has the paper's value as default.

    `radio` names the noise profile of ranges and GPS; `range_sigma_m` (the nominal σ, its
    distance growth scaled alike), `outlier_prob` and `gps_sigma_m` (the GPS bias) override
    the profile's where given. `t0_s` is the clock of the log's first round (any epoch).
    """

    seed: int = 1
    model_config = ConfigDict(allow_inf_nan=False)  # inf s or Hz would never end

    duration_s: float = Field(120.0, gt=0, le=MAX_DURATION_S)
    t0_s: float = 0.0
    radio: RadioName = "typical"
    uav_path: Literal["wavy", "straight"] = "wavy"
    uav_speed_mps: float = Field(5.0, gt=0)  # the speed of the paper's own simulation (§3.1.1)
    walk_speed_mps: float = Field(1.3, gt=0)
    hop2_speed_mps: float = Field(1.0, gt=0)
    n_hop1_static: int = Field(3, ge=0, le=MAX_NODES)
    n_hop1_walking: int = Field(3, ge=0, le=MAX_NODES)
    n_hop2_static: int = Field(2, ge=0, le=MAX_NODES)
    n_hop2_walking: int = Field(1, ge=0, le=MAX_NODES)
    n_hop3_static: int = Field(
        0, ge=0, le=MAX_NODES, description="in the annex north of the building"
    )
    n_hop3_walking: int = Field(0, ge=0, le=MAX_NODES)
    round_hz: float = Field(6.0, gt=0, le=MAX_RATE_HZ)
    gps_hz: float = Field(5.0, gt=0, le=MAX_RATE_HZ)
    gps_sigma_m: float | None = Field(None, gt=0)
    altitude_hz: float = Field(1.0, gt=0, le=MAX_RATE_HZ)
    altitude_sigma_m: float = Field(0.3, gt=0)
    range_sigma_m: float | None = Field(None, gt=0)
    outlier_prob: float | None = Field(None, ge=0, le=1)
    beacon_survey_sigma_m: float = Field(0.03, ge=0)
    piggyback_hop2: bool = True
    ranging: Literal["protocol", "fixed"] = Field(
        "protocol",
        description="protocol: rounds as TrackIO's concurrent ranging runs them "
        "(fgloc.systems.trackio.protocol: who is heard, when each range is taken and arrives, "
        "a round "
        "as long as its schedule); fixed: every round round_hz apart, ranges at fixed offsets",
    )
    floors: int = Field(1, ge=1, description="copies of the floor, one above the other")
    uavs: int = Field(
        1, ge=1, le=len(FACES), description="UAVs per floor, one per face: south, east, north, west"
    )
    hop2_links: int = Field(0, ge=0, description="hop1 nodes a hop2 node ranges (0: all)")
    truth_hz: float = Field(10.0, gt=0, le=MAX_RATE_HZ)
    region: bool = Field(False, description="write the building's footprint as a region record")

    def radio_profile(self) -> RadioProfile:
        """The named profile with this scenario's overrides."""
        profile = radio_profile(self.radio)
        if self.range_sigma_m is not None:
            profile = profile.scaled(self.range_sigma_m)
        if self.outlier_prob is not None:
            profile = dataclasses.replace(profile, outlier_prob=self.outlier_prob)
        if self.gps_sigma_m is not None:
            profile = dataclasses.replace(profile, gps_bias_m=self.gps_sigma_m)
        return profile


@dataclass
class SimNode:
    id: str
    group: str
    trajectory: Trajectory


def office_walls() -> tuple[Wall, ...]:
    """The exterior wall (concrete and glass) and the interior drywall of the floor."""
    x0, y0, x1, y1 = BUILDING
    exterior = [
        Wall(x0, y0, x1, y0, 0.15, 6.0),
        Wall(x1, y0, x1, y1, 0.15, 6.0),
        Wall(x1, y1, x0, y1, 0.15, 6.0),
        Wall(x0, y1, x0, y0, 0.15, 6.0),
    ]
    interior: list[Wall] = []
    for y, doors in ((12.0, (9.0, 29.0, 45.0)), (25.0, (5.0, 24.0, 43.0)), (32.0, (18.0, 38.0))):
        edges = [x0, *sorted(d for door in doors for d in (door, door + 2.0)), x1]
        interior += [
            Wall(a, y, b, y, 0.06, 2.5) for a, b in zip(edges[::2], edges[1::2], strict=True)
        ]
    interior += [Wall(20.0, 12.0, 20.0, 25.0, 0.06, 2.5), Wall(36.0, 25.0, 36.0, 32.0, 0.06, 2.5)]
    return tuple(exterior + interior)


def beacon_positions(uavs: int = 1) -> dict[str, tuple[float, float, float]]:
    """Four beacons on the roof corners of a 5 m x 5 m vehicle, at different heights, for
    each UAV's face (the first four, `beacon1`-`beacon4`, on the south)."""
    corners = ((-2.5, -2.5, 1.0), (2.5, -2.5, 1.8), (2.5, 2.5, 2.6), (-2.5, 2.5, 3.4))
    out = {}
    for k, face in enumerate(FACES[:uavs]):
        cx, cy = face.vehicle_xy
        for i, (dx, dy, z) in enumerate(corners):
            out[f"beacon{4 * k + i + 1}"] = (cx + dx, cy + dy, z)
    return out


def face_beacons(k: int) -> list[str]:
    """The beacons of the `k`-th face's vehicle."""
    return [f"beacon{4 * k + i + 1}" for i in range(4)]


def uav_trajectory(sc: TrackioScenario, k: int = 0) -> SweepPath:
    """The `k`-th face's UAV: 30 m along the face, 10 m out, WAVY or STRAIGHT."""
    a, b = FACES[k].line
    vertices = sinusoid_vertices(a, b, 5.0, 1.0) if sc.uav_path == "wavy" else (a, b)
    return SweepPath(vertices, UAV_Z_M, sc.uav_speed_mps)


def testbed_nodes(sc: TrackioScenario, rng: np.random.Generator) -> list[SimNode]:
    """The nine nodes of §4.2 (in this order) and any extra nodes asked for."""
    z, walk = HELMET_Z_M, sc.walk_speed_mps
    fixed_static1 = [(12.0, 6.0), (24.0, 20.0), (45.0, 5.0)]
    fixed_walk1 = [
        Polyline(((15.0, 8.0), (35.0, 8.0)), z, walk, closed=False),  # LINE, 20 m
        Polyline(regular_polygon((10.0, 18.0), 30.0, 3, np.pi / 2), z, walk, closed=True),
        Polyline(rectangle((28.0, 14.0), 12.0, 8.0), z, walk, closed=True),  # RECT, 40 m
    ]
    fixed_static2 = [(15.0, 40.0), (35.0, 44.0)]
    sinu = sinusoid_vertices((8.0, 38.0), (38.0, 38.0), 2.0, 1.5)
    fixed_walk2 = [Polyline(sinu, z, sc.hop2_speed_mps, closed=False)]

    nodes: list[SimNode] = []
    for i in range(sc.n_hop1_static):
        xy = fixed_static1[i] if i < 3 else _random_xy(rng, 2.0, 23.0)
        nodes.append(SimNode(f"s{i + 1}", "hop1-static", Static((*xy, z))))
    for i in range(sc.n_hop1_walking):
        traj = fixed_walk1[i] if i < 3 else _random_walk(rng, 2.0, 23.0, z, walk)
        nodes.append(SimNode(f"w{i + 1}", "hop1-walking", traj))
    for i in range(sc.n_hop2_static):
        xy = fixed_static2[i] if i < 2 else _random_xy(rng, 34.0, 48.0)
        nodes.append(SimNode(f"d{i + 1}", "hop2-static", Static((*xy, z))))
    for i in range(sc.n_hop2_walking):
        traj = fixed_walk2[i] if i < 1 else _random_walk(rng, 34.0, 48.0, z, sc.hop2_speed_mps)
        nodes.append(SimNode(f"m{i + 1}", "hop2-walking", traj))
    y3 = ANNEX_Y_M
    for i in range(sc.n_hop3_static):
        nodes.append(SimNode(f"e{i + 1}", "hop3-static", Static((*_random_xy(rng, *y3), z))))
    for i in range(sc.n_hop3_walking):
        traj = _random_walk(rng, y3[0], y3[1], z, sc.hop2_speed_mps)
        nodes.append(SimNode(f"n{i + 1}", "hop3-walking", traj))
    return nodes


def _random_xy(rng: np.random.Generator, y_lo: float, y_hi: float) -> tuple[float, float]:
    return float(rng.uniform(2.0, 48.0)), float(rng.uniform(y_lo, y_hi))


def _random_walk(
    rng: np.random.Generator, y_lo: float, y_hi: float, z: float, speed: float
) -> Polyline:
    corner = (float(rng.uniform(2.0, 36.0)), float(rng.uniform(y_lo, y_hi - 6.0)))
    vertices = rectangle(corner, float(rng.uniform(4.0, 12.0)), float(rng.uniform(3.0, 6.0)))
    return Polyline(vertices, z, speed, closed=True, phase_s=float(rng.uniform(0, 30)))


def building_region(sc: TrackioScenario) -> Region:
    """What a responder team knows: its nodes are inside the building, its floors' footprint
    from the floor of the first to the ceiling of the last."""
    x0, y0, x1, y1 = BUILDING
    z_top = FLOOR_Z_M + sc.floors * FLOOR_HEIGHT_M
    polygon = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
    return Region(polygon, True, "building", FLOOR_Z_M, z_top)


def scaled_scenario(n_nodes: int, **options: object) -> TrackioScenario:
    """A testbed of `n_nodes` indoor nodes: the nine-node testbed's mix of groups (3 : 3 : 2 : 1)
    on floors of `NODES_PER_FLOOR`, one UAV each; a hop2 node ranges its four nearest hop1
    nodes of the round (a ranging schedule of bounded length, as a real deployment's)."""
    floors = max(1, -(-n_nodes // NODES_PER_FLOOR))
    per_floor = -(-n_nodes // floors)
    counts = np.floor(per_floor * np.array([3, 3, 2, 1]) / 9).astype(int)
    counts[0] += per_floor - int(counts.sum())
    fields: dict[str, object] = dict(
        n_hop1_static=int(counts[0]),
        n_hop1_walking=int(counts[1]),
        n_hop2_static=int(counts[2]),
        n_hop2_walking=int(counts[3]),
        floors=floors,
        hop2_links=0 if n_nodes <= 9 else 4,
    )
    fields.update(options)
    return TrackioScenario.model_validate(fields)
