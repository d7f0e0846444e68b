"""TrackIO's concurrent ranging protocol (§3.3, Fig. 12-13) as a timing model, and the plain
pairwise two-way ranging it replaces.

A round of the concurrent protocol, in the firmware's order:

1. the UAV broadcasts one POLL to every responder that hears it (hop1 nodes and ground
   beacons);
2. every responder the UAV expects sends its RESP in its node-ID turn; a RESP that does not
   come costs the UAV one timeout slot instead;
3. the UAV broadcasts one FINAL with every RESP's receive time and the hop1 bitmap (Fig. 13);
4. the responders in the bitmap send their DIST_EST in turn: their current range to the UAV, a
   copy of the bitmap, and the hop1-hop2 ranges they took in the previous round (piggyback);
5. each hop2 node, in bitmap order, runs its own POLL / RESPs / FINAL with the hop1 nodes it
   hears; hop1 nodes store the range instead of answering with a DIST_EST;
6. hop3 nodes do the same with the hop2 nodes they hear; a hop2 node carries its stored
   hop2-hop3 ranges on its next FINAL, a hop1 node that hears it relays them on the DIST_EST
   after that, so they reach the UAV two rounds late;

then the UAV starts the next round. Rounds are taken as identical (a steady topology), so a
range that rides on a later round arrives whole round latencies after it was measured.

Times come from a DW1000 frame model (`airtime_s`) and one turnaround per message, chosen so
that a pairwise POLL / RESP / FINAL exchange takes the 16.7 ms the paper quotes (§2). No GTSAM:
this is about airtime, not estimation.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from fgloc.core.errors import ConfigError

NodeId = int
UAV: NodeId = 0
"""The UAV's ID; nodes and beacons have IDs from 1."""

# --- DW1000 frame timing. The paper gives only the 16.7 ms exchange; the mode is my choice:
# 110 kbps, 16 MHz PRF, 1024-symbol preamble, Decawave's long-range mode, which fits the
# 30-60 m indoor links of Fig. 5. Symbol and bit times as in the DW1000 User Manual.
PREAMBLE_SYMBOL_S = 993.59e-9
"""One preamble symbol at 16 MHz PRF, s."""
PREAMBLE_SYMBOLS = 1024
SFD_SYMBOLS = 64
"""The start-of-frame delimiter at 110 kbps, symbols."""
PHR_S = 21 * 8205.13e-9
"""The 21-bit PHY header, sent at 110 kbps, s."""
DATA_RATE_BPS = 110e3
MAC_OVERHEAD_BYTES = 11
"""802.15.4 data frame with short addresses and PAN ID compression: frame control 2, sequence
1, PAN 2, destination 2, source 2, FCS 2."""
MAX_FRAME_BYTES = 1023
"""The DW1000's extended frame length (the standard's limit is 127)."""

FUNCTION_CODE_BYTES = 1
TIMESTAMP_BYTES = 4
"""A 40-bit DW1000 timestamp sent as its low 32 bits, as Decawave's DS-TWR examples do."""
RANGE_BYTES = 2
"""A range in cm."""
PIGGYBACK_BYTES = 1 + RANGE_BYTES
"""One piggybacked range: the other node's ID and the range."""

POLL_PAYLOAD_BYTES = FUNCTION_CODE_BYTES
RESP_PAYLOAD_BYTES = FUNCTION_CODE_BYTES + 1  # + the responder's activity byte
PAIR_FINAL_PAYLOAD_BYTES = FUNCTION_CODE_BYTES + 3 * TIMESTAMP_BYTES  # POLL tx, RESP rx, FINAL tx
REPORT_PAYLOAD_BYTES = FUNCTION_CODE_BYTES + 1 + RANGE_BYTES  # sequential: one range, one ID

TWR_EXCHANGE_S = 16.7e-3
"""One pairwise POLL / RESP / FINAL exchange on the DW1000 (TrackIO §2)."""


def airtime_s(payload_bytes: int) -> float:
    """How long a DW1000 frame with this payload is on the air, s."""
    frame = payload_bytes + MAC_OVERHEAD_BYTES
    if frame > MAX_FRAME_BYTES:
        raise ConfigError(f"a {frame}-byte frame exceeds the DW1000's {MAX_FRAME_BYTES} bytes")
    shr = (PREAMBLE_SYMBOLS + SFD_SYMBOLS) * PREAMBLE_SYMBOL_S
    return shr + PHR_S + 8 * frame / DATA_RATE_BPS


POLL_AIRTIME_S = airtime_s(POLL_PAYLOAD_BYTES)
RESP_AIRTIME_S = airtime_s(RESP_PAYLOAD_BYTES)
PAIR_FINAL_AIRTIME_S = airtime_s(PAIR_FINAL_PAYLOAD_BYTES)
TURNAROUND_S = (TWR_EXCHANGE_S - POLL_AIRTIME_S - RESP_AIRTIME_S - PAIR_FINAL_AIRTIME_S) / 3
"""After every message: the receiver's processing, its receive-to-transmit switch and the guard
before the next frame. One per message, so POLL + RESP + FINAL slots sum to 16.7 ms."""
RESP_SLOT_S = RESP_AIRTIME_S + TURNAROUND_S
"""One responder's turn."""
TIMEOUT_MARGIN_S = 0.5e-3
"""How much longer than a RESP slot the initiator listens before it gives a turn up (chosen)."""
RESP_TIMEOUT_S = RESP_SLOT_S + TIMEOUT_MARGIN_S


def final_payload_bytes(responders: int, bitmap_bits: int, piggybacked: int = 0) -> int:
    """A concurrent FINAL: POLL and FINAL transmit times, each RESP's receive time, the bitmap
    and the ranges a hop2 node carries for hop3 nodes."""
    return (
        FUNCTION_CODE_BYTES
        + (2 + responders) * TIMESTAMP_BYTES
        + math.ceil(bitmap_bits / 8)
        + piggybacked * PIGGYBACK_BYTES
    )


def dist_est_payload_bytes(bitmap_bits: int, piggybacked: int) -> int:
    """A DIST_EST: the node's own range to the UAV, the bitmap, and the piggybacked ranges."""
    return (
        FUNCTION_CODE_BYTES
        + RANGE_BYTES
        + math.ceil(bitmap_bits / 8)
        + piggybacked * PIGGYBACK_BYTES
    )


@dataclass(frozen=True)
class Topology:
    """Who hears whom in one round. `hop2` maps each hop2 node to the hop1 nodes it hears,
    `hop3` each hop3 node to the hop2 nodes it hears. Beacons are ranged by the UAV like hop1
    responders but range nobody else."""

    hop1: tuple[NodeId, ...]
    hop2: Mapping[NodeId, frozenset[NodeId]] = field(default_factory=dict)
    hop3: Mapping[NodeId, frozenset[NodeId]] = field(default_factory=dict)
    beacons: tuple[NodeId, ...] = ()

    def all_ids(self) -> list[NodeId]:
        return [*self.hop1, *self.beacons, *self.hop2, *self.hop3]


@dataclass(frozen=True)
class Event:
    """One transmission (or a timeout: nobody transmits, `sender` waits in vain)."""

    t_start_s: float
    t_end_s: float
    sender: NodeId
    kind: str  # POLL, RESP, FINAL, DIST_EST, REPORT, TIMEOUT
    receivers: frozenset[NodeId]
    block: NodeId = UAV
    """Whose POLL / RESP / FINAL sequence this is part of (the initiator)."""


@dataclass(frozen=True)
class RangeTiming:
    """Range (a, b), a the initiator: when it was measured (the end of its FINAL, in this
    round) and when it reaches the UAV (whole rounds later if it rides on a later round)."""

    a: NodeId
    b: NodeId
    measured_s: float
    arrives_s: float

    @property
    def age_s(self) -> float:
        return self.arrives_s - self.measured_s


@dataclass
class Schedule:
    events: list[Event]
    latency_s: float
    ranges: list[RangeTiming]
    skipped: list[str] = field(default_factory=list)
    """Nodes left out of the round, and why (a hop2 node that hears no hop1 node)."""

    @property
    def update_hz(self) -> float:
        return 1.0 / self.latency_s if self.latency_s > 0 else math.inf

    def transmissions(self) -> list[Event]:
        return [e for e in self.events if e.kind != "TIMEOUT"]


def _check(
    topology: Topology,
) -> tuple[dict[NodeId, list[NodeId]], dict[NodeId, list[NodeId]], list[str]]:
    """The hop2 and hop3 neighbour lists in ID order, with nodes that hear nobody skipped."""
    ids = topology.all_ids()
    seen: set[NodeId] = set()
    for i in ids:
        if not isinstance(i, int) or i <= UAV:
            raise ConfigError(f"node ID {i!r}: IDs are integers from 1 ({UAV} is the UAV)")
        if i in seen:
            raise ConfigError(f"node ID {i} appears twice in the topology")
        seen.add(i)
    skipped: list[str] = []
    hop1 = set(topology.hop1)
    hop2: dict[NodeId, list[NodeId]] = {}
    for n, heard in sorted(topology.hop2.items()):
        for h in heard:
            if h not in seen:
                raise ConfigError(f"hop2 node {n} hears node {h}, which is not in the topology")
            if h not in hop1:
                raise ConfigError(f"hop2 node {n} hears node {h}, which is not a hop1 node")
        if not heard:
            skipped.append(f"hop2 node {n} hears no hop1 node: left out of the round")
            continue
        hop2[n] = sorted(heard)
    hop3: dict[NodeId, list[NodeId]] = {}
    for n, heard in sorted(topology.hop3.items()):
        for h in heard:
            if h not in seen:
                raise ConfigError(f"hop3 node {n} hears node {h}, which is not in the topology")
            if h not in topology.hop2:
                raise ConfigError(f"hop3 node {n} hears node {h}, which is not a hop2 node")
        live = sorted(h for h in heard if h in hop2)
        if not live:
            skipped.append(f"hop3 node {n} hears no hop2 node in the round: left out of it")
            continue
        hop3[n] = live
    return hop2, hop3, skipped


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0
        self.events: list[Event] = []

    def send(
        self, sender: NodeId, kind: str, payload: int, receivers: Iterable[NodeId], block: NodeId
    ) -> Event:
        air = airtime_s(payload)
        event = Event(self.t, self.t + air, sender, kind, frozenset(receivers), block)
        self.events.append(event)
        self.t += air + TURNAROUND_S
        return event

    def timeout(self, waiter: NodeId, block: NodeId) -> Event:
        event = Event(self.t, self.t + RESP_TIMEOUT_S, waiter, "TIMEOUT", frozenset(), block)
        self.events.append(event)
        self.t += RESP_TIMEOUT_S
        return event


def _heard_by(node: NodeId, neighbours: Mapping[NodeId, list[NodeId]]) -> list[NodeId]:
    """The nodes whose neighbour lists hold `node` (who overhears it one hop further out)."""
    return [n for n, heard in neighbours.items() if node in heard]


def concurrent_round(topology: Topology, lost: Iterable[tuple[NodeId, NodeId]] = ()) -> Schedule:
    """One round of TrackIO's concurrent ranging. `lost` holds (initiator, responder) pairs
    whose RESP does not arrive this round: the initiator waits a timeout slot in that turn, no
    range is taken, and a responder lost to the UAV is left out of the bitmap (no DIST_EST).
    Piggybacked payloads assume the previous round had the same topology and no losses."""
    hop2, hop3, skipped = _check(topology)
    lost_set = set(lost)
    ids = set(topology.all_ids()) | {UAV}
    for a, b in lost_set:
        if a not in ids or b not in ids:
            raise ConfigError(f"lost RESP ({a}, {b}) names a node not in the topology")
    bitmap_bits = max(topology.all_ids(), default=0)  # one bit per node ID
    clock = _Clock()
    measured: list[tuple[NodeId, NodeId, float]] = []

    def block(
        initiator: NodeId,
        responders: list[NodeId],
        poll_receivers: Iterable[NodeId],
        overhear: Mapping[NodeId, list[NodeId]],
        piggybacked: int,
        final_receivers: Iterable[NodeId],
    ) -> list[NodeId]:
        clock.send(initiator, "POLL", POLL_PAYLOAD_BYTES, poll_receivers, initiator)
        answered = []
        for r in responders:
            if (initiator, r) in lost_set:
                clock.timeout(initiator, initiator)
                continue
            clock.send(
                r, "RESP", RESP_PAYLOAD_BYTES, [initiator, *_heard_by(r, overhear)], initiator
            )
            answered.append(r)
        payload = final_payload_bytes(len(answered), bitmap_bits, piggybacked)
        final = clock.send(initiator, "FINAL", payload, final_receivers, initiator)
        measured.extend((initiator, r, final.t_end_s) for r in answered)
        return answered

    # hop1 and beacons with the UAV
    responders = sorted([*topology.hop1, *topology.beacons])
    bitmap = block(UAV, responders, responders, hop2, 0, responders)
    # who relays each hop2 node's hop2-hop3 ranges: its lowest-ID hop1 neighbour in the bitmap
    relayer = {n: next((h for h in heard if h in bitmap), None) for n, heard in hop2.items()}
    uav_arrival: dict[NodeId, float] = {}
    for h in bitmap:
        carried = sum(1 for heard in hop2.values() if h in heard)
        carried += sum(
            sum(1 for hs in hop3.values() if n in hs) for n, r in relayer.items() if r == h
        )
        event = clock.send(
            h,
            "DIST_EST",
            dist_est_payload_bytes(bitmap_bits, carried),
            [UAV, *_heard_by(h, hop2)],
            UAV,
        )
        uav_arrival[h] = event.t_end_s
    for n, heard in hop2.items():
        stored = sum(1 for hs in hop3.values() if n in hs)
        receivers = [*heard, *_heard_by(n, hop3)]
        block(n, heard, receivers, hop3, stored, receivers)
    for n, heard in hop3.items():
        block(n, heard, heard, {}, 0, heard)
    latency = clock.t

    ranges = []
    for a, b, t in measured:
        if a == UAV:
            arrives = uav_arrival.get(b, math.inf)
        elif a in hop2:  # b is hop1: stored, sent on its next round's DIST_EST
            arrives = uav_arrival[b] + latency if b in uav_arrival else math.inf
        else:  # a is hop3, b hop2: on b's next FINAL, then its relayer's DIST_EST after that
            r = relayer.get(b)
            arrives = uav_arrival[r] + 2 * latency if r in uav_arrival else math.inf
        ranges.append(RangeTiming(a, b, t, arrives))
    return Schedule(clock.events, latency, ranges, skipped)


def sequential_round(topology: Topology) -> Schedule:
    """Plain pairwise two-way ranging: one full 16.7 ms POLL / RESP / FINAL exchange per pair
    (the UAV with each hop1 node and beacon, each hop2 node with each hop1 node it hears, each
    hop3 node with each hop2 node it hears), each range reported to the UAV in its own message
    by the responder that computed it (a hop2 responder's through its lowest-ID hop1 neighbour),
    nothing shared by broadcast."""
    hop2, hop3, skipped = _check(topology)
    clock = _Clock()
    ranges = []

    def exchange(a: NodeId, b: NodeId, path: list[NodeId]) -> None:
        clock.send(a, "POLL", POLL_PAYLOAD_BYTES, [b], a)
        clock.send(b, "RESP", RESP_PAYLOAD_BYTES, [a], a)
        final = clock.send(a, "FINAL", PAIR_FINAL_PAYLOAD_BYTES, [b], a)
        hops = [b, *path, UAV]
        report = final
        for sender, receiver in itertools.pairwise(hops):
            report = clock.send(sender, "REPORT", REPORT_PAYLOAD_BYTES, [receiver], a)
        ranges.append(RangeTiming(a, b, final.t_end_s, report.t_end_s))

    for b in sorted([*topology.hop1, *topology.beacons]):
        exchange(UAV, b, [])
    for n, heard in hop2.items():
        for h in heard:
            exchange(n, h, [])
    for n, heard in hop3.items():
        for h in heard:
            exchange(n, h, [hop2[h][0]])
    return Schedule(clock.events, clock.t, ranges, skipped)
