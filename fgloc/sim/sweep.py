"""Floor finding (TrackIO §3.5) as a simulator: the testbed's floor repeated in a building of
several floors, and one UAV that climbs through them once while flying its path along the
face, then tracks at the middle floor's height.

The building: floor k's slab at `FLOOR_Z_M + k · FLOOR_HEIGHT_M` (the testbed's floor and
the copies above it, as `fgloc.sim.trackio` stacks them), the office walls on every floor,
and a concrete slab between floors that a link through it pays for in loss and, in NLOS
episodes, in excess range, as a wall does. Each floor gets the testbed's nine nodes (static
ones moved a little, walkers started at another point of their loops), IDs `f<k+1>-<id>`.

The manoeuvre (§3.5: "up and down through a short vertical distance that spans the target
floors"): the UAV hovers 10 m off the face at the middle of its WAVY path and climbs at
`climb_mps` from `SWEEP_MARGIN_M` below the lowest floor's helmets to as far above the
highest's (or only to `sweep_floors` floors: a sweep that misses the top ones) and back
down; then it rises to the middle floor's helmet height and flies the WAVY path from its
middle, tracking. Ranging as in the testbed: the UAV POLLs
its four ground beacons and every node; each node it did not reach ranges the nodes it
did (its `hop2_links` nearest, on any floor). The log has no `altitude` records (unless
`altitude_hz` asks for the true floors' heights, the reference of the benchmark).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fgloc.core.records import Altitude, Anchor, Fix, Range, Record, Truth
from fgloc.io.logformat import write_log
from fgloc.sim import MAX_DURATION_S, MAX_RATE_HZ
from fgloc.sim.testbed import (
    BUILDING,
    FLOOR_HEIGHT_M,
    FLOOR_Z_M,
    HELMET_Z_M,
    UAV_ID,
    SimNode,
    TrackioScenario,
    beacon_positions,
    office_walls,
    testbed_nodes,
    uav_trajectory,
)
from fgloc.sim.trajectories import Polyline, Raised, Static, SweepPath
from fgloc.world.radio import RadioModel, RadioName, RangeChannel, Wall, gps_errors, radio_profile

SWEEP_MARGIN_M = 2.5  # the sweep reaches this far beyond the outer floors' helmets
CARRY_M = HELMET_Z_M - FLOOR_Z_M  # a node's height above its floor's slab (a helmet)
SLAB = {"bias_m": 0.25, "loss_db": 10.0}  # a concrete floor: NLOS excess mean, link loss


class SweepScenario(BaseModel):
    """Options of the floor-finding run; the testbed's values where it has them."""

    seed: int = 1
    model_config = ConfigDict(allow_inf_nan=False)  # inf s or Hz would never end

    duration_s: float = Field(45.0, gt=0, le=MAX_DURATION_S)
    t0_s: float = 0.0
    radio: RadioName = "typical"
    floors: int = Field(3, ge=1, description="floors with nodes, one above the other")
    sweep_floors: int | None = Field(
        None, ge=1, description="floors the sweep reaches, from the lowest (None: all)"
    )
    climb_mps: float = Field(0.5, gt=0, description="the UAV's vertical speed in the sweep")
    bob_m: float = Field(2.0, ge=0, description="the sweep bobs up and down this much")
    bob_period_s: float = Field(4.0, gt=0, description="in this period")
    settle_s: float = Field(3.0, ge=0, description="the UAV hovers this long before it climbs")
    uav_speed_mps: float = Field(5.0, gt=0)
    round_hz: float = Field(6.0, gt=0, le=MAX_RATE_HZ)
    gps_hz: float = Field(5.0, gt=0, le=MAX_RATE_HZ)
    hop2_links: int = Field(4, ge=0, description="nodes a hop2 node ranges (0: all)")
    altitude_hz: float | None = Field(
        None,
        gt=0,
        le=MAX_RATE_HZ,
        description="also write each node's true height this often (a reference)",
    )
    altitude_sigma_m: float = Field(0.3, gt=0)
    truth_hz: float = Field(10.0, gt=0, le=MAX_RATE_HZ)

    def floor_z_m(self) -> list[float]:
        """The slab height of every floor with nodes, lowest first."""
        return [FLOOR_Z_M + k * FLOOR_HEIGHT_M for k in range(self.floors)]

    def sweep_span_m(self) -> tuple[float, float]:
        """The lowest and highest the UAV goes in the sweep (its bobbing included)."""
        reached = min(self.sweep_floors or self.floors, self.floors)
        top = FLOOR_Z_M + (reached - 1) * FLOOR_HEIGHT_M + CARRY_M
        return HELMET_Z_M - SWEEP_MARGIN_M, top + SWEEP_MARGIN_M

    def sweep_end_s(self) -> float:
        """When the sweep ends (s since the log's start): the UAV then leaves its hover."""
        return uav_climb(self).sweep_end_s

    def track_z_m(self) -> float:
        """The UAV's height after the sweep: the middle floor's helmets."""
        return HELMET_Z_M + 0.5 * (self.floors - 1) * FLOOR_HEIGHT_M


@dataclass(frozen=True)
class ClimbPath:
    """The UAV: hovering at the middle of its horizontal path (`horizontal`, a `SweepPath`
    whose heights are ignored), it climbs at `climb_mps` from `z_lo_m` to `z_hi_m` and comes
    back down (the sweep), then rises to `z_track_m` and flies the path from its middle."""

    horizontal: SweepPath
    z_lo_m: float
    z_hi_m: float
    z_track_m: float
    climb_mps: float
    bob_m: float = 0.0
    bob_period_s: float = 4.0
    settle_s: float = 0.0

    @property
    def sweep_end_s(self) -> float:
        return self.settle_s + 2.0 * (self.z_hi_m - self.z_lo_m) / self.climb_mps

    def heights(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, float)
        half = 0.5 * (self.sweep_end_s + self.settle_s)
        sweep = np.maximum(self.z_hi_m - self.climb_mps * np.abs(t - half), self.z_lo_m)
        bob = self.bob_m * np.sin(
            2 * np.pi * np.maximum(t - self.settle_s, 0.0) / self.bob_period_s
        )
        sweep = sweep + bob
        after = np.minimum(self.z_lo_m + self.climb_mps * (t - self.sweep_end_s), self.z_track_m)
        return np.where(t <= self.sweep_end_s, sweep, after)

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, float)
        pts = np.asarray(self.horizontal.vertices, float)
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        middle_s = 0.5 * length / self.horizontal.speed_mps  # s(t) = L/2 there
        flying = self.horizontal.positions(np.maximum(t - self.sweep_end_s, 0.0) + middle_s)
        return np.column_stack([flying[:, :2], self.heights(t)])


@dataclass
class SweepOutput:
    """A simulated sweep: the log (anchors first, then arrival order), 10 Hz truth, and
    each node's true floor (index into `floor_z_m`)."""

    records: list[Record]
    truth: list[Truth]
    nodes: list[SimNode]
    floor_of: dict[str, int]
    floor_z_m: list[float]
    sweep_end_s: float
    scenario: SweepScenario
    stats: dict[str, int] = field(default_factory=dict)


def building_slabs(sc: SweepScenario) -> list[float]:
    """Every slab of the building from the ground up to the roof over the top floor."""
    lowest = FLOOR_Z_M - FLOOR_HEIGHT_M * np.floor(FLOOR_Z_M / FLOOR_HEIGHT_M)
    return [float(z) for z in np.arange(lowest, sc.floor_z_m()[-1] + FLOOR_HEIGHT_M + 1e-9, 3.5)]


def slab_crossings(p_a: np.ndarray, p_b: np.ndarray, slabs: list[float]) -> list[Wall]:
    """The slabs the straight path from `p_a` to `p_b` passes through inside the building,
    each as a `Wall` (its segment (x0, z, x1, z) names the slab; only its bias and loss
    are used by the radio)."""
    x0, y0, x1, y1 = BUILDING
    out = []
    for z in slabs:
        if (p_a[2] - z) * (p_b[2] - z) >= 0:
            continue
        u = (z - p_a[2]) / (p_b[2] - p_a[2])
        x, y = p_a[:2] + u * (p_b[:2] - p_a[:2])
        if x0 <= x <= x1 and y0 <= y <= y1:
            out.append(Wall(x0, z, x1, z, SLAB["bias_m"], SLAB["loss_db"]))
    return out


def sweep_nodes(sc: SweepScenario, rng: np.random.Generator) -> tuple[list[SimNode], dict]:
    """The testbed's nine nodes on every floor: static ones moved up to 2 m, walkers started
    at a random point of their loops."""
    base = TrackioScenario(seed=sc.seed)
    nodes, floor_of = [], {}
    for k in range(sc.floors):
        for n in testbed_nodes(base, rng):
            traj = n.trajectory
            if isinstance(traj, Static):
                xy = np.asarray(traj.world_p[:2]) + rng.uniform(-2.0, 2.0, 2)
                traj = Static((float(xy[0]), float(xy[1]), traj.world_p[2]))
            elif isinstance(traj, Polyline):
                traj = dataclasses.replace(traj, phase_s=float(rng.uniform(0.0, 30.0)))
            node_id = f"f{k + 1}-{n.id}"
            nodes.append(SimNode(node_id, n.group, Raised(traj, k * FLOOR_HEIGHT_M)))  # type: ignore[arg-type]
            floor_of[node_id] = k
    return nodes, floor_of


def uav_climb(sc: SweepScenario) -> ClimbPath:
    lowest, highest = sc.sweep_span_m()
    z_lo = lowest + sc.bob_m  # the climb's ends, so that the bobbing stays within the span
    z_hi = max(highest - sc.bob_m, z_lo)
    horizontal = uav_trajectory(TrackioScenario(uav_speed_mps=sc.uav_speed_mps))
    flat = SweepPath(horizontal.vertices, 0.0, horizontal.speed_mps, alt_wobble_m=0.0)
    return ClimbPath(
        flat, z_lo, z_hi, sc.track_z_m(), sc.climb_mps, sc.bob_m, sc.bob_period_s, sc.settle_s
    )


class _Ranging:
    """The exchanges of one run: walls and slabs, loss, the profile's errors, arrival order."""

    def __init__(self, sc: SweepScenario, rng: np.random.Generator) -> None:
        self.sc, self.rng = sc, rng
        self.walls = office_walls()
        self.slabs = building_slabs(sc)
        self.channel = RangeChannel(radio_profile(sc.radio), rng)
        self.link = RadioModel()
        self.items: list[tuple[float, int, Record]] = []

    def emit(self, arrival_s: float, record: Record) -> None:
        self.items.append((arrival_s, len(self.items), record))

    def try_range(
        self, t_s: float, arrival_s: float, a: str, b: str, p_a: np.ndarray, p_b: np.ndarray
    ) -> bool:
        walls = self.link.crossings(p_a, p_b, self.walls) + slab_crossings(p_a, p_b, self.slabs)
        d = float(np.linalg.norm(p_a - p_b))
        if self.rng.random() >= self.link.success_prob(d, walls):
            return False
        measured, _ = self.channel.measure(t_s, a, b, d, walls)
        rx = self.link.rx_dbm(d, walls, self.rng)
        sigma = self.channel.profile.sigma_m
        rec = Range(float(self.sc.t0_s + t_s), a, b, round(measured, 4), sigma, round(rx, 1))
        self.emit(arrival_s, rec)
        return True

    def ordered(self) -> list[Record]:
        return [r for _, _, r in sorted(self.items, key=lambda item: (item[0], item[1]))]


def simulate_sweep(sc: SweepScenario) -> SweepOutput:
    """Run the sweep scenario: the log, its truth, and where the floors are."""
    rng = np.random.default_rng(sc.seed)
    nodes, floor_of = sweep_nodes(sc, rng)
    uav = SimNode(UAV_ID, "uav", uav_climb(sc))  # type: ignore[arg-type]
    beacons = beacon_positions()
    radio = _Ranging(sc, rng)
    stats = {"rounds": 0, "uav_ranges": 0, "hop2_ranges": 0}
    period = 1.0 / sc.round_hz
    times = np.arange(0.0, sc.duration_s, period)
    uav_p = uav.trajectory.positions(times)
    node_p = {n.id: n.trajectory.positions(times) for n in nodes}
    for k, t in enumerate(times):
        arrival = float(t) + 0.6 * period
        for bid, bxyz in beacons.items():
            got = radio.try_range(float(t), arrival, UAV_ID, bid, uav_p[k], np.array(bxyz))
            stats["uav_ranges"] += int(got)
        hop1 = [
            n.id
            for n in nodes
            if radio.try_range(float(t), arrival, UAV_ID, n.id, uav_p[k], node_p[n.id][k])
        ]
        stats["uav_ranges"] += len(hop1)
        stats["hop2_ranges"] += _hop2(radio, float(t), nodes, hop1, node_p, k)
    stats["rounds"] = len(times)
    _gps(radio, sc, uav, rng)
    if sc.altitude_hz is not None:
        _altitudes(radio, sc, nodes)
    anchors: list[Record] = [
        Anchor(bid, _round3(np.asarray(b) + rng.normal(0, 0.03, 3)), 0.03)
        for bid, b in beacons.items()
    ]
    truth = _truth(sc, [uav, *nodes])
    climb = uav.trajectory
    assert isinstance(climb, ClimbPath)
    return SweepOutput(
        anchors + radio.ordered(),
        truth,
        [uav, *nodes],
        floor_of,
        sc.floor_z_m(),
        climb.sweep_end_s,
        sc,
        stats,
    )


def _hop2(
    radio: _Ranging,
    t: float,
    nodes: list[SimNode],
    hop1: list[str],
    node_p: dict[str, np.ndarray],
    k: int,
) -> int:
    """Each node the UAV missed ranges its `hop2_links` nearest hop1 nodes (piggybacked:
    they arrive a round late)."""
    period = 1.0 / radio.sc.round_hz
    arrival = t + period + 0.6 * period
    got = 0
    for n in (n for n in nodes if n.id not in hop1):
        p = node_p[n.id][k]
        peers = sorted(hop1, key=lambda h: float(np.linalg.norm(node_p[h][k] - p)))
        for h in peers[: radio.sc.hop2_links or None]:
            got += radio.try_range(t + 0.5 * period, arrival, n.id, h, p, node_p[h][k])
    return got


def _gps(radio: _Ranging, sc: SweepScenario, uav: SimNode, rng: np.random.Generator) -> None:
    profile = radio_profile(sc.radio)
    times = np.arange(0.013, sc.duration_s, 1.0 / sc.gps_hz)
    errors = gps_errors(profile, len(times), 1.0 / sc.gps_hz, rng)
    for t, p, err in zip(times, uav.trajectory.positions(times), errors, strict=True):
        fix = Fix(float(sc.t0_s + t), UAV_ID, _round3(p + err), profile.gps_bias_m)
        radio.emit(float(t) + 0.01, fix)


def _altitudes(radio: _Ranging, sc: SweepScenario, nodes: list[SimNode]) -> None:
    assert sc.altitude_hz is not None
    for i, n in enumerate(nodes):
        z = float(n.trajectory.positions(np.zeros(1))[0, 2])
        offset = (0.07 + 0.61 * i / len(nodes)) / sc.altitude_hz
        for t in np.arange(offset, sc.duration_s, 1.0 / sc.altitude_hz):
            rec = Altitude(float(sc.t0_s + t), n.id, z, sc.altitude_sigma_m)
            radio.emit(float(t) + 0.01, rec)


def _truth(sc: SweepScenario, nodes: list[SimNode]) -> list[Truth]:
    times = np.arange(0.0, sc.duration_s, 1.0 / sc.truth_hz)
    per_node = {n.id: n.trajectory.positions(times) for n in nodes}
    return [
        Truth(
            float(sc.t0_s + t),
            n.id,
            _round3(per_node[n.id][k]),
            group=n.group,
        )
        for k, t in enumerate(times)
        for n in nodes
    ]


def _round3(v: np.ndarray) -> tuple[float, float, float]:
    return (round(float(v[0]), 4), round(float(v[1]), 4), round(float(v[2]), 4))


def write_sweep(out: SweepOutput, out_dir: Path) -> tuple[Path, Path, Path]:
    """Write `log.jsonl`, `truth.jsonl`, `scenario.json` and `building.json` (the floors'
    slab heights, which `fgloc floors` reads, and each node's true floor) into `out_dir`."""
    from fgloc.io.names import SWEEP_SIMULATION
    from fgloc.io.outputs import own_files

    log_path, truth_path = out_dir / "log.jsonl", out_dir / "truth.jsonl"
    building_path = out_dir / "building.json"
    building = {
        "floor_z_m": out.floor_z_m,
        "sweep_end_t": out.scenario.t0_s + out.sweep_end_s,
        "true_floor": out.floor_of,
    }
    with own_files(out_dir, SWEEP_SIMULATION):  # fgloc's earlier ones replaced, no others
        write_log(log_path, out.records)
        write_log(truth_path, out.truth)
        (out_dir / "scenario.json").write_text(out.scenario.model_dump_json(indent=2) + "\n")
        building_path.write_text(json.dumps(building, indent=2) + "\n")
    return log_path, truth_path, building_path
