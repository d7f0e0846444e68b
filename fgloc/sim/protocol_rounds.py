"""The simulated testbed's rounds as TrackIO's concurrent ranging protocol runs them
(`fgloc.systems.trackio.protocol`): who is heard decides each round's topology, the protocol's
schedule decides when each range is taken and when it reaches the ground station, and the
round lasts as long as the schedule (never shorter than the scenario's round period).

Per round, every link is drawn once (a link either completes its exchanges this round or
not): the UAV's to the beacons and nodes; a node the UAV did not reach, to the hop1 nodes
(hop2 if any answers, at most `hop2_links` of them, the nearest); a node reached by neither,
to the hop2 nodes (hop3). A beacon the UAV does not hear costs the UAV a timeout slot. A
range whose relay did not happen (a hop3 node's hop2 neighbour without a hop1 relayer) never
arrives and is counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from fgloc.systems.trackio.protocol import UAV, Schedule, Topology, concurrent_round

Positions = Callable[[str, float], np.ndarray]  # (node id, run time s) -> position (m)
LinkDraw = Callable[[str, str, np.ndarray, np.ndarray], bool]  # does this link complete?


@dataclass(frozen=True)
class PlannedRange:
    """A range the round takes: initiator `a`, responder `b`, when it is measured and when
    it reaches the station (run time, s)."""

    a: str
    b: str
    t_s: float
    arrival_s: float


@dataclass(frozen=True)
class ProtocolRound:
    t_s: float
    latency_s: float
    hops: dict[str, int]
    ranges: list[PlannedRange]
    lost_in_relay: int
    schedule: Schedule


@dataclass
class ProtocolRounds:
    """Rounds of one UAV with its beacons and nodes."""

    uav_id: str
    beacons: list[str]
    nodes: list[str]
    hop2_links: int = 0

    def __post_init__(self) -> None:
        order = [*self.beacons, *self.nodes]
        self._int = {n: i + 1 for i, n in enumerate(order)} | {self.uav_id: UAV}
        self._name = {i: n for n, i in self._int.items()}

    def round(self, t_s: float, at: Positions, link: LinkDraw) -> ProtocolRound:
        """Round starting at run time `t_s`: its topology from the links drawn at the
        positions at `t_s`, then its schedule."""
        here = {n: at(n, t_s) for n in [self.uav_id, *self.beacons, *self.nodes]}
        uav = here[self.uav_id]
        heard_beacons = [b for b in self.beacons if link(self.uav_id, b, uav, here[b])]
        hop1 = [n for n in self.nodes if link(self.uav_id, n, uav, here[n])]
        rest = [n for n in self.nodes if n not in hop1]
        hop2 = self._hear(rest, hop1, here, link, self.hop2_links)
        hop3 = self._hear([n for n in rest if n not in hop2], list(hop2), here, link, 0)
        topology = Topology(
            hop1=tuple(self._int[n] for n in hop1),
            hop2={self._int[n]: frozenset(self._int[h] for h in hs) for n, hs in hop2.items()},
            hop3={self._int[n]: frozenset(self._int[h] for h in hs) for n, hs in hop3.items()},
            beacons=tuple(self._int[b] for b in self.beacons),
        )
        lost = [(UAV, self._int[b]) for b in self.beacons if b not in heard_beacons]
        schedule = concurrent_round(topology, lost)
        period = max(schedule.latency_s, 1e-9)
        planned, lost_in_relay = [], 0
        for r in schedule.ranges:
            if not math.isfinite(r.arrives_s):
                lost_in_relay += 1
                continue
            planned.append(
                PlannedRange(
                    self._name[r.a], self._name[r.b], t_s + r.measured_s, t_s + r.arrives_s
                )
            )
        hops = {n: 1 for n in hop1} | {n: 2 for n in hop2} | {n: 3 for n in hop3}
        return ProtocolRound(t_s, period, hops, planned, lost_in_relay, schedule)

    @staticmethod
    def _hear(
        nodes: list[str],
        upstream: list[str],
        here: Mapping[str, np.ndarray],
        link: LinkDraw,
        max_links: int,
    ) -> dict[str, list[str]]:
        """Each node's upstream neighbours whose links complete (the nearest `max_links`
        tried, 0: all); nodes with none are left out."""
        out: dict[str, list[str]] = {}
        for n in nodes:
            peers = list(upstream)
            if max_links and len(peers) > max_links:
                d = [float(np.linalg.norm(here[h] - here[n])) for h in peers]
                peers = [peers[i] for i in np.argsort(d)[:max_links]]
            heard = [h for h in peers if link(n, h, here[n], here[h])]
            if heard:
                out[n] = heard
        return out
