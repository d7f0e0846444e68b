"""`fgloc bench protocol`: round latency and update rate of TrackIO's concurrent ranging
(§3.3) against plain pairwise two-way ranging, on growing topologies.

Each topology has n indoor nodes and four ground beacons (the paper's UAV fix, §3.4; §5.4
counts them as hop1). A fixed share of the nodes is in hop2, each hop2 node hearing
`hop2_hears` hop1 nodes (consecutive IDs, wrapping). The issue's targets: 9 nodes + 4 beacons
(the paper's 13 devices) at 6 Hz or more; concurrent at least 3x faster than sequential at 20.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from fgloc.bench.harness import Col, table
from fgloc.core.errors import ConfigError
from fgloc.systems.trackio.protocol import Topology, concurrent_round, sequential_round

SIZES = (5, 9, 20, 50, 100)


def bench_topology(
    n: int, beacons: int = 4, hop2_share: float = 1 / 3, hop2_hears: int = 3
) -> Topology:
    """n nodes (IDs 1..n, the last round(n * hop2_share) in hop2) and beacons after them."""
    if n < 1:
        raise ConfigError(f"a topology needs at least one node, not {n}")
    n_hop2 = min(n - 1, int(n * hop2_share))
    hop1 = tuple(range(1, n - n_hop2 + 1))
    hears = min(hop2_hears, len(hop1))
    hop2 = {
        len(hop1) + 1 + k: frozenset(hop1[(k + j) % len(hop1)] for j in range(hears))
        for k in range(n_hop2)
    }
    return Topology(hop1=hop1, hop2=hop2, beacons=tuple(range(n + 1, n + 1 + beacons)))


@dataclass(frozen=True)
class ProtocolRow:
    nodes: int
    beacons: int
    hop1: int
    hop2: int
    concurrent_s: float
    sequential_s: float

    @property
    def speedup(self) -> float:
        return self.sequential_s / self.concurrent_s


def protocol_bench(
    sizes: Iterable[int] = SIZES, beacons: int = 4, hop2_share: float = 1 / 3, hop2_hears: int = 3
) -> list[ProtocolRow]:
    rows = []
    for n in sizes:
        t = bench_topology(n, beacons, hop2_share, hop2_hears)
        rows.append(
            ProtocolRow(
                n,
                len(t.beacons),
                len(t.hop1),
                len(t.hop2),
                concurrent_round(t).latency_s,
                sequential_round(t).latency_s,
            )
        )
    return rows


def format_protocol(rows: list[ProtocolRow]) -> str:
    columns = [
        Col("nodes", 5),
        Col("beacons", 7, before=" "),
        Col("hop1", 4, before=" "),
        Col("hop2", 4, before=" "),
        Col("concurrent ms", 13, ".1f", before=" "),
        Col("Hz", 6, ".2f", before=" "),
        Col("sequential ms", 13, ".1f", before=" "),
        Col("Hz", 6, ".2f", before=" "),
        Col("speed-up", 8, lambda v: f"{v:.2f}x", before=" "),
    ]
    lines = [
        [
            r.nodes,
            r.beacons,
            r.hop1,
            r.hop2,
            r.concurrent_s * 1e3,
            1 / r.concurrent_s,
            r.sequential_s * 1e3,
            1 / r.sequential_s,
            r.speedup,
        ]
        for r in rows
    ]
    return table(columns, lines, rule=False)


def simulated_rounds(seeds: Iterable[int], duration_s: float = 60.0) -> str:
    """How the simulated testbed's rounds ran under the protocol (`ranging: protocol`): the
    round latency (median, p90), the update rate, and each node-round's hop, per seed."""
    import numpy as np

    from fgloc.sim.trackio import TrackioScenario, simulate_trackio

    lines = [f"simulated testbed (9 nodes + 4 beacons), protocol rounds, {duration_s:.0f} s:"]
    for seed in seeds:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s))
        latency = np.array(sim.round_latencies_s)
        hops = [h for rounds in sim.hops.values() for _, hs in rounds for h in hs.values()]
        share = {k: hops.count(k) / max(len(hops), 1) for k in (1, 2, 3)}
        lines.append(
            f"  seed {seed}: {len(latency)} rounds, latency median {np.median(latency) * 1e3:.1f}"
            f" ms, p90 {np.percentile(latency, 90) * 1e3:.1f} ms, {len(latency) / duration_s:.2f}"
            f" Hz; node-rounds at hop 1 / 2 / 3: {share[1]:.0%} / {share[2]:.0%} / {share[3]:.0%}"
        )
    return "\n".join(lines)
