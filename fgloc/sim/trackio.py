"""The TrackIO testbed (§4.2, §5) as a simulator.

A UAV flies a WAVY or STRAIGHT 30 m path about 10 m outside the face (y = 0) of a 50 m x 50 m
office floor and runs concurrent two-way ranging at 6 Hz: one POLL to every responder that
hears it (the hop1 nodes of that round and the four ground beacons), then each node that did
not hear it (hop2 this round) ranges the hop1 nodes it reaches. hop1-hop2 ranges reach the
ground station piggybacked on the next round's DIST_EST, so they arrive up to one round late,
as in §3.3. Beacons sit at different heights on the corners of a 5 m x 5 m vehicle; the UAV
also has a GPS whose error wanders slowly with 2-3 m magnitude; indoor nodes report their
known floor height. Link loss grows with distance and walls (Fig. 5), walls add positive NLOS
excess, and a few ranges are gross outliers.

Node groups: hop1 3 static + 3 walking (LINE, TRIANGLE, RECT with sharp turns), hop2
2 static + 1 walking (SINU); more nodes of each group are placed at random when asked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from fgloc.logformat import write_log
from fgloc.measurements import Altitude, Anchor, Fix, Range, Record, Truth
from fgloc.sim.radio import RadioModel, Wall
from fgloc.sim.trajectories import (
    Polyline,
    Static,
    SweepPath,
    Trajectory,
    rectangle,
    regular_polygon,
    sinusoid_vertices,
)

UAV_ID = "uav"
FLOOR_Z_M = 6.0
HELMET_Z_M = FLOOR_Z_M + 1.6
UAV_Z_M = 8.0
BUILDING = (0.0, 0.0, 50.0, 50.0)  # x0, y0, x1, y1 of the floor, face at y = 0


class TrackioScenario(BaseModel):
    """Options of the simulated testbed; every field has the paper's value as default."""

    seed: int = 1
    duration_s: float = Field(120.0, gt=0)
    t0_s: float = 0.0
    uav_path: Literal["wavy", "straight"] = "wavy"
    uav_speed_mps: float = Field(5.0, gt=0)  # the speed of the paper's own simulation (§3.1.1)
    walk_speed_mps: float = Field(1.3, gt=0)
    hop2_speed_mps: float = Field(1.0, gt=0)
    n_hop1_static: int = Field(3, ge=0)
    n_hop1_walking: int = Field(3, ge=0)
    n_hop2_static: int = Field(2, ge=0)
    n_hop2_walking: int = Field(1, ge=0)
    round_hz: float = Field(6.0, gt=0)
    gps_hz: float = Field(5.0, gt=0)
    gps_sigma_m: float = Field(2.5, gt=0)
    altitude_hz: float = Field(1.0, gt=0)
    altitude_sigma_m: float = Field(0.3, gt=0)
    range_sigma_m: float = Field(0.10, gt=0)
    outlier_prob: float = Field(0.005, ge=0, le=1)
    beacon_survey_sigma_m: float = Field(0.03, ge=0)
    piggyback_hop2: bool = True
    truth_hz: float = Field(10.0, gt=0)


@dataclass
class SimNode:
    id: str
    group: str
    trajectory: Trajectory


@dataclass
class SimOutput:
    """A simulated run: the measurement log in arrival order, the truth, and the layout."""

    records: list[Record]
    truth: list[Truth]
    nodes: list[SimNode]
    beacons: dict[str, tuple[float, float, float]]
    walls: tuple[Wall, ...]
    scenario: TrackioScenario
    stats: dict[str, int] = field(default_factory=dict)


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


def beacon_positions() -> dict[str, tuple[float, float, float]]:
    """Four beacons on the roof corners of a 5 m x 5 m vehicle, at different heights."""
    cx, cy = 25.0, -22.0
    corners = ((-2.5, -2.5, 1.0), (2.5, -2.5, 1.8), (2.5, 2.5, 2.6), (-2.5, 2.5, 3.4))
    return {f"beacon{i + 1}": (cx + dx, cy + dy, z) for i, (dx, dy, z) in enumerate(corners)}


def uav_trajectory(sc: TrackioScenario) -> SweepPath:
    if sc.uav_path == "wavy":
        vertices = sinusoid_vertices((10.0, -10.0), (40.0, -10.0), 5.0, 1.0)
    else:
        vertices = ((10.0, -10.0), (40.0, -10.0))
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
    """Arrival-ordered record buffer: records are emitted in the order they reach the station."""

    def __init__(self) -> None:
        self.items: list[tuple[float, int, Record]] = []

    def emit(self, arrival_s: float, record: Record) -> None:
        self.items.append((arrival_s, len(self.items), record))

    def ordered(self) -> list[Record]:
        return [r for _, _, r in sorted(self.items, key=lambda item: (item[0], item[1]))]


def simulate_trackio(sc: TrackioScenario) -> SimOutput:
    """Run the scenario: the log (anchors first, then arrival order) and 10 Hz truth."""
    rng = np.random.default_rng(sc.seed)
    walls = office_walls()
    beacons = beacon_positions()
    nodes = testbed_nodes(sc, rng)
    uav = SimNode(UAV_ID, "uav", uav_trajectory(sc))
    indoor_radio = RadioModel(sigma_m=sc.range_sigma_m * 0.5, outlier_prob=sc.outlier_prob)
    outdoor_radio = RadioModel(sigma_m=sc.range_sigma_m * 0.5, outlier_prob=sc.outlier_prob / 2)
    clock = _Clock()
    stats: dict[str, int] = {"rounds": 0, "uav_ranges": 0, "hop2_ranges": 0, "hop2_rounds": 0}

    round_times = sc.t0_s + np.arange(0.0, sc.duration_s, 1.0 / sc.round_hz)
    t_rel = round_times - sc.t0_s
    uav_at_rounds = uav.trajectory.positions(t_rel)
    node_at_rounds = {n.id: n.trajectory.positions(t_rel) for n in nodes}
    period = 1.0 / sc.round_hz
    sigma = sc.range_sigma_m
    for k, t_k in enumerate(round_times):
        stats["rounds"] += 1
        uav_p = uav_at_rounds[k]
        arrival = t_k + 0.6 * period
        for bid, bxyz in beacons.items():
            _maybe_range(
                clock,
                arrival,
                t_k,
                UAV_ID,
                bid,
                uav_p,
                np.array(bxyz),
                (),
                outdoor_radio,
                rng,
                sigma,
                stats,
                "uav_ranges",
            )
        hop1: list[str] = []
        for n in nodes:
            p = node_at_rounds[n.id][k]
            link_walls = indoor_radio.crossings(uav_p, p, walls)
            d = float(np.linalg.norm(uav_p - p))
            if rng.random() < indoor_radio.success_prob(d, link_walls):
                hop1.append(n.id)
                _emit_range(
                    clock, arrival, t_k, UAV_ID, n.id, d, link_walls, indoor_radio, rng, sigma
                )
                stats["uav_ranges"] += 1
        hop2 = [n for n in nodes if n.id not in hop1]
        delay = period if sc.piggyback_hop2 else 0.0
        for j, n in enumerate(hop2):
            t_j = t_k + period * (0.3 + 0.6 * j / max(1, len(hop2)))
            p_j = n.trajectory.positions(np.array([t_j - sc.t0_s]))[0]
            got = 0
            for h in hop1:
                p_h = _position_of(nodes, h, t_j - sc.t0_s)
                link_walls = indoor_radio.crossings(p_j, p_h, walls)
                d = float(np.linalg.norm(p_j - p_h))
                if rng.random() < indoor_radio.success_prob(d, link_walls):
                    _emit_range(
                        clock,
                        t_k + delay + 0.6 * period,
                        t_j,
                        n.id,
                        h,
                        d,
                        link_walls,
                        indoor_radio,
                        rng,
                        sigma,
                    )
                    got += 1
            stats["hop2_ranges"] += got
            stats["hop2_rounds"] += int(got > 0)

    _emit_gps(clock, sc, uav, rng)
    _emit_altitudes(clock, sc, nodes, rng)
    anchors: list[Record] = [
        Anchor(bid, _perturb(bxyz, sc.beacon_survey_sigma_m, rng), sc.beacon_survey_sigma_m or None)
        for bid, bxyz in beacons.items()
    ]
    truth = _truth(sc, [uav, *nodes])
    return SimOutput(anchors + clock.ordered(), truth, [uav, *nodes], beacons, walls, sc, stats)


def _position_of(nodes: list[SimNode], node_id: str, t_rel: float) -> np.ndarray:
    node = next(n for n in nodes if n.id == node_id)
    return node.trajectory.positions(np.array([t_rel]))[0]


def _maybe_range(
    clock: _Clock,
    arrival: float,
    t: float,
    a: str,
    b: str,
    p_a: np.ndarray,
    p_b: np.ndarray,
    walls: tuple[Wall, ...],
    radio: RadioModel,
    rng: np.random.Generator,
    sigma: float,
    stats: dict[str, int],
    counter: str,
) -> None:
    d = float(np.linalg.norm(p_a - p_b))
    if rng.random() < radio.success_prob(d, list(walls)):
        _emit_range(clock, arrival, t, a, b, d, list(walls), radio, rng, sigma)
        stats[counter] += 1


def _emit_range(
    clock: _Clock,
    arrival: float,
    t: float,
    a: str,
    b: str,
    d: float,
    walls: list[Wall],
    radio: RadioModel,
    rng: np.random.Generator,
    sigma: float,
) -> None:
    measured = radio.measure(d, walls, rng)
    rx = radio.rx_dbm(d, walls, rng)
    clock.emit(arrival, Range(float(t), a, b, round(measured, 4), sigma, round(rx, 1)))


def _emit_gps(clock: _Clock, sc: TrackioScenario, uav: SimNode, rng: np.random.Generator) -> None:
    """GPS fixes with an error that wanders (Gauss-Markov, 60 s) plus white noise."""
    times = np.arange(0.013, sc.duration_s, 1.0 / sc.gps_hz)
    truth = uav.trajectory.positions(times)
    tau, dt = 60.0, 1.0 / sc.gps_hz
    axis_sigma = np.array([0.75, 0.75, 1.0]) * sc.gps_sigma_m
    phi = np.exp(-dt / tau)
    bias = rng.normal(0.0, axis_sigma)
    for t, p in zip(times, truth, strict=True):
        bias = phi * bias + np.sqrt(1 - phi**2) * rng.normal(0.0, axis_sigma)
        xyz = p + bias + rng.normal(0.0, 0.3, 3)
        rec = Fix(float(sc.t0_s + t), UAV_ID, _round3(xyz), sc.gps_sigma_m)
        clock.emit(sc.t0_s + t + 0.01, rec)


def _emit_altitudes(
    clock: _Clock, sc: TrackioScenario, nodes: list[SimNode], rng: np.random.Generator
) -> None:
    """Each indoor node reports its known floor height (helmet height above the floor)."""
    for i, node in enumerate(nodes):
        offset = (0.07 + 0.61 * i / max(1, len(nodes))) / sc.altitude_hz
        for t in np.arange(offset, sc.duration_s, 1.0 / sc.altitude_hz):
            rec = Altitude(float(sc.t0_s + t), node.id, HELMET_Z_M, sc.altitude_sigma_m)
            clock.emit(sc.t0_s + t + 0.01, rec)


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
    """Write `log.jsonl`, `truth.jsonl` and `scenario.json` into `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path, truth_path = out_dir / "log.jsonl", out_dir / "truth.jsonl"
    write_log(log_path, out.records)
    write_log(truth_path, out.truth)
    (out_dir / "scenario.json").write_text(out.scenario.model_dump_json(indent=2) + "\n")
    return log_path, truth_path
