"""The TrackIO testbed (§4.2, §5) as a simulator: the run of a `TrackioScenario`
(`fgloc.sim.testbed`: the building, the beacons, the UAV's path and the nodes).

The UAV runs concurrent two-way ranging in rounds: one POLL to every responder that
hears it (the hop1 nodes of that round and the four ground beacons), then each node that did
not hear it (hop2 this round) ranges the hop1 nodes it reaches (hop3: the hop2 nodes).
hop1-hop2 ranges reach the ground station piggybacked on the next round's DIST_EST, so they
arrive a round late, as in §3.3. The UAV also has a GPS whose error wanders slowly; indoor
nodes report their known floor height.
Link loss grows with distance and walls (Fig. 5). How noisy ranges and GPS are is the
scenario's radio profile (`fgloc.world.radio.PROFILES`): white noise, positive NLOS excess in
episodes on a share of wall crossings, a few gross outliers, the GPS bias and how fast it
wanders. The default, `typical`, keeps the numbers of the simulator before profiles (its
NLOS excess now comes in episodes).

Rounds (`ranging`): by default as TrackIO's concurrent ranging protocol runs them
(`fgloc.sim.protocol_rounds`): the round's links decide who is hop1, hop2 or hop3, the
protocol's schedule when each range is taken and when it arrives, and a round lasts as long
as its schedule (about 0.23 s for the testbed, not the paper's 1/6 s). `fixed` keeps the
earlier rounds, `round_hz` apart with ranges at fixed offsets. Several UAVs (`uavs`) fly
outside different faces of the building, each with its own vehicle of four beacons and its
own GPS; a node may be ranged by any of them.

`TrackioScenario`, `UAV_ID`, `scaled_scenario` and `building_region` are importable from here
too, beside the simulation they configure.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgloc.core.records import Altitude, Anchor, Fix, Range, Record, Truth
from fgloc.io.logformat import write_log
from fgloc.sim.protocol_rounds import ProtocolRounds
from fgloc.sim.testbed import (
    FACES,
    FLOOR_HEIGHT_M,
    UAV_ID,
    SimNode,
    TrackioScenario,
    beacon_positions,
    building_region,
    face_beacons,
    office_walls,
    scaled_scenario,
    testbed_nodes,
    uav_trajectory,
)
from fgloc.sim.trajectories import Polyline, Raised, Static, SweepPath, Trajectory
from fgloc.world.radio import RadioModel, RadioProfile, RangeChannel, RangeLabel, Wall, gps_errors

__all__ = [  # the testbed's names the benchmarks, commands and tests take from here
    "UAV_ID",
    "SimOutput",
    "TrackioScenario",
    "building_region",
    "scaled_scenario",
    "simulate_trackio",
    "write_simulation",
]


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

    def round_hz_achieved(self) -> float:
        """Rounds a second each UAV ran, the mean over UAVs: under the protocol a round lasts
        as long as its schedule, so fewer than the scenario's `round_hz`; fixed: that rate."""
        if not self.hops:  # fixed rounds: the count is every UAV's
            return self.stats.get("rounds", 0) / self.scenario.duration_s
        return float(np.mean([len(r) for r in self.hops.values()])) / self.scenario.duration_s

    def scenario_json(self) -> str:
        """`scenario.json`: the scenario, its `round_hz` written as `round_hz_nominal` (the
        most rounds a second, as set) next to `round_hz_achieved` (as simulated)."""
        fields = self.scenario.model_dump(mode="json")
        out = {k: v for k, v in fields.items() if k != "round_hz"}
        at = list(fields).index("round_hz")
        rates = {
            "round_hz_nominal": fields["round_hz"],
            "round_hz_achieved": round(self.round_hz_achieved(), 3),
        }
        items = list(out.items())
        return json.dumps(dict(items[:at] + list(rates.items()) + items[at:]), indent=2) + "\n"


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
        sigma = self.channel.profile.declared_sigma_m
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
        (out_dir / "scenario.json").write_text(out.scenario_json())
        with (out_dir / "labels.jsonl").open("w", encoding="utf-8") as f:
            for label in out.labels:
                row = {"type": "range_label", **_rounded(dataclasses.asdict(label))}
                f.write(json.dumps(row))
                f.write("\n")
    return log_path, truth_path


def _rounded(row: dict[str, object]) -> dict[str, object]:
    return {k: round(v, 4) if isinstance(v, float) and k != "t" else v for k, v in row.items()}
