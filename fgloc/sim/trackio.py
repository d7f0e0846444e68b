"""The TrackIO testbed (§4.2, §5) as a simulator.

A UAV flies a WAVY or STRAIGHT 30 m path about 10 m outside the face (y = 0) of a 50 m x 50 m
office floor and runs concurrent two-way ranging in rounds: one POLL to every responder that
hears it (the hop1 nodes of that round and the four ground beacons), then each node that did
not hear it (hop2 this round) ranges the hop1 nodes it reaches (hop3: the hop2 nodes).
hop1-hop2 ranges reach the ground station piggybacked on the next round's DIST_EST, so they
arrive a round late, as in §3.3. Beacons sit at different heights on the corners of a
5 m x 5 m vehicle; the UAV also has a GPS whose error wanders slowly; indoor nodes report
their known floor height.
Link loss grows with distance and walls (Fig. 5). How noisy ranges and GPS are is the
scenario's radio profile (`fgloc.world.radio.PROFILES`): white noise, positive NLOS excess in
episodes on a share of wall crossings, a few gross outliers, the GPS bias and how fast it
wanders. The default, `typical`, keeps the numbers of the simulator before profiles (its
NLOS excess now comes in episodes).

Node groups: hop1 3 static + 3 walking (LINE, TRIANGLE, RECT with sharp turns), hop2
2 static + 1 walking (SINU); more nodes of each group are placed at random when asked, and
hop3 nodes (none by default) in an annex north of the building that only hop2 nodes reach.

Rounds (`ranging`): by default as TrackIO's concurrent ranging protocol runs them
(`fgloc.sim.protocol_rounds`): the round's links decide who is hop1, hop2 or hop3, the
protocol's schedule when each range is taken and when it arrives, and a round lasts as long
as its schedule (about 0.23 s for the testbed, not the paper's 1/6 s). `fixed` keeps the
earlier rounds, `round_hz` apart with ranges at fixed offsets. Several UAVs (`uavs`) fly
outside different faces of the building, each with its own vehicle of four beacons and its
own GPS; a node may be ranged by any of them.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fgloc.core.records import Altitude, Anchor, Fix, Range, Record, Region, Truth
from fgloc.io.logformat import write_log
from fgloc.sim import MAX_DURATION_S, MAX_NODES, MAX_RATE_HZ
from fgloc.sim.protocol_rounds import ProtocolRounds
from fgloc.sim.trajectories import (
    Polyline,
    Raised,
    Static,
    SweepPath,
    Trajectory,
    rectangle,
    regular_polygon,
    sinusoid_vertices,
)
from fgloc.world.radio import (
    RadioModel,
    RadioName,
    RadioProfile,
    RangeChannel,
    RangeLabel,
    Wall,
    gps_errors,
    radio_profile,
)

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


@dataclass
class SimOutput:
    """A simulated run: the measurement log in arrival order, the truth, and the layout.

    `labels` says what each range was made of (true distance, noise, NLOS, outlier), in the
    order the ranges were taken, with times on the log's clock; it is never part of the log.
    """

    records: list[Record]
    truth: list[Truth]
    nodes: list[SimNode]
    beacons: dict[str, tuple[float, float, float]]
    walls: tuple[Wall, ...]
    scenario: TrackioScenario
    stats: dict[str, int] = field(default_factory=dict)
    labels: list[RangeLabel] = field(default_factory=list)
    # with the protocol's rounds: each UAV's rounds, their start (log clock) and true hops,
    # and how long each round took (s)
    hops: dict[str, list[tuple[float, dict[str, int]]]] = field(default_factory=dict)
    round_latencies_s: list[float] = field(default_factory=list)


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


class _Clock:
    """Arrival-ordered record buffer: records are emitted in the order they reach the station.

    Arrival times are on the run's own clock (s since its start), so the order does not
    depend on `t0_s`."""

    def __init__(self) -> None:
        self.items: list[tuple[float, int, Record]] = []

    def emit(self, arrival_s: float, record: Record) -> None:
        self.items.append((arrival_s, len(self.items), record))

    def ordered(self) -> list[Record]:
        return [r for _, _, r in sorted(self.items, key=lambda item: (item[0], item[1]))]


@dataclass
class _Radio:
    """The ranging of one run: which exchanges complete, what they measure, where they go."""

    sc: TrackioScenario
    walls: tuple[Wall, ...]
    rng: np.random.Generator
    channel: RangeChannel
    clock: _Clock = field(default_factory=_Clock)
    link: RadioModel = field(default_factory=RadioModel)
    labels: list[RangeLabel] = field(default_factory=list)

    def _path(self, p_a: np.ndarray, p_b: np.ndarray) -> tuple[list[Wall], float]:
        """The walls between two points and their distance (m)."""
        return self.link.crossings(p_a, p_b, self.walls), float(np.linalg.norm(p_a - p_b))

    def _completes(self, walls: list[Wall], d: float) -> bool:
        return bool(self.rng.random() < self.link.success_prob(d, walls))

    def link_ok(self, a: str, b: str, p_a: np.ndarray, p_b: np.ndarray) -> bool:
        """Draw whether the link `a`-`b` completes its exchanges (one draw a round)."""
        return self._completes(*self._path(p_a, p_b))

    def take(
        self,
        t_s: float,
        arrival_s: float,
        a: str,
        b: str,
        p_a: np.ndarray,
        p_b: np.ndarray,
        outlier_scale: float = 1.0,
    ) -> None:
        """Measure the range `a` to `b` at run time `t_s` (its link completed)."""
        self._measure(t_s, arrival_s, a, b, *self._path(p_a, p_b), outlier_scale)

    def _measure(
        self,
        t_s: float,
        arrival_s: float,
        a: str,
        b: str,
        walls: list[Wall],
        d: float,
        outlier_scale: float,
    ) -> None:
        measured, label = self.channel.measure(t_s, a, b, d, walls, outlier_scale)
        rx = self.link.rx_dbm(d, walls, self.rng)
        t = float(self.sc.t0_s + t_s)
        sigma = self.channel.profile.sigma_m
        self.clock.emit(arrival_s, Range(t, a, b, round(measured, 4), sigma, round(rx, 1)))
        self.labels.append(dataclasses.replace(label, t=t))

    def try_range(
        self,
        t_s: float,
        arrival_s: float,
        a: str,
        b: str,
        p_a: np.ndarray,
        p_b: np.ndarray,
        outlier_scale: float = 1.0,
    ) -> bool:
        """Range `a` to `b` at run time `t_s` if the exchange completes; True if it did."""
        walls, d = self._path(p_a, p_b)
        if not self._completes(walls, d):
            return False
        self._measure(t_s, arrival_s, a, b, walls, d, outlier_scale)
        return True


def simulate_trackio(sc: TrackioScenario) -> SimOutput:
    """Run the scenario: the log (anchors first, then arrival order), 10 Hz truth, labels.

    With `floors` > 1 the floor is repeated `FLOOR_HEIGHT_M` apart, each with its own nodes
    (IDs prefixed `f<k>-` above the first) and its own UAV (`uav`, then `uav<k+1>`) flying
    at that floor's height and ranging the same ground beacons; a floor's ranging stays on
    that floor (each UAV runs its own channel)."""
    rng = np.random.default_rng(sc.seed)
    walls = office_walls()
    beacons = beacon_positions(sc.uavs)
    floors = [_floor(sc, k, rng) for k in range(sc.floors)]
    profile = sc.radio_profile()
    radio = _Radio(sc, walls, rng, RangeChannel(profile, rng))
    stats: dict[str, int] = {"rounds": 0, "uav_ranges": 0, "hop2_ranges": 0, "hop2_rounds": 0}

    hops: dict[str, list[tuple[float, dict[str, int]]]] = {}
    latencies: list[float] = []
    if sc.ranging == "protocol":
        for uavs, nodes in floors:
            for k, uav in enumerate(uavs):
                mine = {b: beacons[b] for b in face_beacons(k)}
                _protocol_rounds(radio, uav, nodes, mine, stats, hops, latencies)
    else:
        round_times = np.arange(0.0, sc.duration_s, 1.0 / sc.round_hz)
        for uavs, nodes in floors:
            node_at_rounds = {n.id: n.trajectory.positions(round_times) for n in nodes}
            for j, uav in enumerate(uavs):
                mine = {b: beacons[b] for b in face_beacons(j)}
                uav_at_rounds = uav.trajectory.positions(round_times)
                for k, t_k in enumerate(round_times):
                    here = {n.id: node_at_rounds[n.id][k] for n in nodes}
                    hop1 = _uav_round(radio, float(t_k), uav, uav_at_rounds[k], mine, here, stats)
                    _hop2_round(radio, float(t_k), nodes, hop1, stats)
        stats["rounds"] = len(round_times)

    for uavs, nodes in floors:
        for uav in uavs:
            _emit_gps(radio.clock, sc, profile, uav, rng)
        _emit_altitudes(radio.clock, sc, nodes)
    anchors: list[Record] = [
        Anchor(bid, _perturb(bxyz, sc.beacon_survey_sigma_m, rng), sc.beacon_survey_sigma_m or None)
        for bid, bxyz in beacons.items()
    ]
    everyone = [n for uavs, nodes in floors for n in (*uavs, *nodes)]
    truth = _truth(sc, everyone)
    regions: list[Record] = [building_region(sc)] if sc.region else []
    records = anchors + regions + radio.clock.ordered()
    return SimOutput(
        records, truth, everyone, beacons, walls, sc, stats, radio.labels, hops, latencies
    )


def _protocol_rounds(
    radio: _Radio,
    uav: SimNode,
    nodes: list[SimNode],
    beacons: dict[str, tuple[float, float, float]],
    stats: dict[str, int],
    hops: dict[str, list[tuple[float, dict[str, int]]]],
    latencies: list[float],
) -> None:
    """One UAV's rounds under the concurrent protocol (`fgloc.sim.protocol_rounds`)."""
    sc = radio.sc
    trajectories = {n.id: n.trajectory for n in (uav, *nodes)}
    fixed = {b: np.asarray(p, dtype=float) for b, p in beacons.items()}

    def at(node_id: str, t_s: float) -> np.ndarray:
        if node_id in fixed:
            return fixed[node_id]
        return trajectories[node_id].positions(np.array([t_s]))[0]

    rounds = ProtocolRounds(uav.id, list(beacons), [n.id for n in nodes], sc.hop2_links)
    t_s = 0.0
    while t_s < sc.duration_s:
        rnd = rounds.round(t_s, at, radio.link_ok)
        for r in rnd.ranges:
            if r.t_s >= sc.duration_s:
                continue
            scale = 0.5 if r.b in fixed else 1.0  # outdoors and short: half the outliers
            radio.take(r.t_s, r.arrival_s, r.a, r.b, at(r.a, r.t_s), at(r.b, r.t_s), scale)
            kind = "uav_ranges" if r.a == uav.id else f"hop{rnd.hops.get(r.a, 0)}_ranges"
            stats[kind] = stats.get(kind, 0) + 1
        stats["ranges_lost_in_relay"] = stats.get("ranges_lost_in_relay", 0) + rnd.lost_in_relay
        stats["rounds"] = stats.get("rounds", 0) + 1
        hops.setdefault(uav.id, []).append((float(sc.t0_s + t_s), rnd.hops))
        latencies.append(rnd.latency_s)
        t_s += max(1.0 / sc.round_hz, rnd.latency_s)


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


def _floor(
    sc: TrackioScenario, k: int, rng: np.random.Generator
) -> tuple[list[SimNode], list[SimNode]]:
    """Floor `k`'s UAVs and nodes: the testbed raised by k floors."""
    dz = k * FLOOR_HEIGHT_M
    prefix = f"f{k + 1}-" if k else ""
    nodes = [
        SimNode(prefix + n.id, n.group, Raised(_unraised(n.trajectory), dz))
        for n in testbed_nodes(sc, rng)
    ]
    uavs = []
    for j, face in enumerate(FACES[: sc.uavs]):
        base = UAV_ID if j == 0 else f"{UAV_ID}-{face.name}"
        uav_id = base if k == 0 else f"{base}{k + 1}"
        uavs.append(SimNode(uav_id, "uav", Raised(uav_trajectory(sc, j), dz)))
    return uavs, nodes


def _unraised(traj: Trajectory) -> Static | Polyline | SweepPath:
    assert not isinstance(traj, Raised)
    return traj


def _uav_round(
    radio: _Radio,
    t_k: float,
    uav: SimNode,
    uav_p: np.ndarray,
    beacons: dict[str, tuple[float, float, float]],
    nodes_p: dict[str, np.ndarray],
    stats: dict[str, int],
) -> dict[str, np.ndarray]:
    """The UAV's POLL of round `t_k`: its beacons, then the nodes that hear it (hop1, with
    where they are)."""
    arrival = t_k + 0.6 / radio.sc.round_hz
    for bid, bxyz in beacons.items():  # outdoors and short: half the outliers
        got = radio.try_range(t_k, arrival, uav.id, bid, uav_p, np.array(bxyz), 0.5)
        stats["uav_ranges"] += int(got)
    hop1 = {n: p for n, p in nodes_p.items() if radio.try_range(t_k, arrival, uav.id, n, uav_p, p)}
    stats["uav_ranges"] += len(hop1)
    return hop1


def _hop2_round(
    radio: _Radio,
    t_k: float,
    nodes: list[SimNode],
    hop1: dict[str, np.ndarray],
    stats: dict[str, int],
) -> None:
    """Each node the UAV did not reach ranges this round's hop1 nodes in turn (with
    `hop2_links`, only that many, the nearest)."""
    period = 1.0 / radio.sc.round_hz
    arrival = t_k + (period if radio.sc.piggyback_hop2 else 0.0) + 0.6 * period
    hop2 = [n for n in nodes if n.id not in hop1]
    by_id = {n.id: n for n in nodes}
    for j, n in enumerate(hop2):
        t_j = t_k + period * (0.3 + 0.6 * j / max(1, len(hop2)))
        p_j = n.trajectory.positions(np.array([t_j]))[0]
        peers = list(hop1)
        if radio.sc.hop2_links and len(peers) > radio.sc.hop2_links:
            d = [float(np.linalg.norm(hop1[h] - p_j)) for h in peers]
            peers = [peers[i] for i in np.argsort(d)[: radio.sc.hop2_links]]
        got = 0
        for h in peers:
            p_h = by_id[h].trajectory.positions(np.array([t_j]))[0]
            got += radio.try_range(t_j, arrival, n.id, h, p_j, p_h)
        stats["hop2_ranges"] += got
        stats["hop2_rounds"] += int(got > 0)


def _emit_gps(
    clock: _Clock,
    sc: TrackioScenario,
    profile: RadioProfile,
    uav: SimNode,
    rng: np.random.Generator,
) -> None:
    """GPS fixes with the profile's wandering bias plus white noise; sigma is the bias."""
    times = np.arange(0.013, sc.duration_s, 1.0 / sc.gps_hz)
    errors = gps_errors(profile, len(times), 1.0 / sc.gps_hz, rng)
    truth = uav.trajectory.positions(times)
    for t, p, err in zip(times, truth, errors, strict=True):
        rec = Fix(float(sc.t0_s + t), uav.id, _round3(p + err), profile.gps_bias_m)
        clock.emit(float(t) + 0.01, rec)


def _emit_altitudes(clock: _Clock, sc: TrackioScenario, nodes: list[SimNode]) -> None:
    """Each indoor node reports its known floor height (helmet height above the floor)."""
    for i, node in enumerate(nodes):
        offset = (0.07 + 0.61 * i / max(1, len(nodes))) / sc.altitude_hz
        z_m = float(node.trajectory.positions(np.zeros(1))[0, 2])  # its floor's helmet height
        for t in np.arange(offset, sc.duration_s, 1.0 / sc.altitude_hz):
            rec = Altitude(float(sc.t0_s + t), node.id, z_m, sc.altitude_sigma_m)
            clock.emit(float(t) + 0.01, rec)


def _truth(sc: TrackioScenario, nodes: list[SimNode]) -> list[Truth]:
    times = np.arange(0.0, sc.duration_s, 1.0 / sc.truth_hz)
    out: list[Truth] = []
    per_node = {n.id: n.trajectory.positions(times) for n in nodes}
    for k, t in enumerate(times):
        for n in nodes:
            out.append(Truth(float(sc.t0_s + t), n.id, _round3(per_node[n.id][k]), group=n.group))
    return out


def _perturb(
    xyz: tuple[float, float, float], sigma: float, rng: np.random.Generator
) -> tuple[float, float, float]:
    return _round3(np.asarray(xyz) + rng.normal(0.0, sigma, 3))


def _round3(v: np.ndarray | tuple[float, ...]) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return (round(float(a[0]), 4), round(float(a[1]), 4), round(float(a[2]), 4))


def write_simulation(out: SimOutput, out_dir: Path) -> tuple[Path, Path]:
    """Write `log.jsonl`, `truth.jsonl`, `scenario.json` and `labels.jsonl` into `out_dir`.

    `labels.jsonl` is not a log: one `range_label` object per range of the log, matched to
    it by (`t`, `a`, `b`), with its `true_m` distance and the `noise_m`, `nlos_m` and
    `outlier_m` parts of its error, `walls` crossed and how many of them were NLOS."""
    from fgloc.io.names import TRACKIO_SIMULATION
    from fgloc.io.outputs import own_files

    log_path, truth_path = out_dir / "log.jsonl", out_dir / "truth.jsonl"
    with own_files(out_dir, TRACKIO_SIMULATION):  # fgloc's earlier ones replaced, no others
        write_log(log_path, out.records)
        write_log(truth_path, out.truth)
        (out_dir / "scenario.json").write_text(out.scenario.model_dump_json(indent=2) + "\n")
        with (out_dir / "labels.jsonl").open("w", encoding="utf-8") as f:
            for label in out.labels:
                row = {"type": "range_label", **_rounded(dataclasses.asdict(label))}
                f.write(json.dumps(row))
                f.write("\n")
    return log_path, truth_path


def _rounded(row: dict[str, object]) -> dict[str, object]:
    return {k: round(v, 4) if isinstance(v, float) and k != "t" else v for k, v in row.items()}
