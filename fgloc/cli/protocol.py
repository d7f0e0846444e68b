"""`fgloc bench protocol` (TrackIO's concurrent ranging against pairwise two-way ranging) and
`fgloc bench multihop` (hops, hop3 and several UAVs), thin typer layers over
`fgloc.bench.protocol` and `fgloc.bench.multihop`; `fgloc.cli.main` puts them on the app."""

from __future__ import annotations

from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, check_config
from fgloc.cli.types import (
    IntList,
    RadiosOpt,
    counts_of,
    counts_option,
    duration_option,
    seeds_of,
    seeds_option,
)


def bench_multihop_cmd(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: RadiosOpt = "all",
    config: Annotated[str | None, typer.Option(help="estimator configuration (YAML)")] = None,
) -> None:
    """Multi-hop tracking with hop3 nodes, hop estimates against the simulator's, two UAVs,
    and the re-fix of turning hop1 nodes by hop2 nodes, on the protocol's rounds."""
    from fgloc.bench.multihop import format_multihop, multihop_bench
    from fgloc.core.config import load_config
    from fgloc.world.radio import radio_names

    seed_list = list(seeds)
    rows = multihop_bench(seed_list, duration, radio_names(radio), load_config(config))
    typer.echo(format_multihop(rows, seed_list, duration))


def bench_protocol_cmd(
    sizes: Annotated[IntList, counts_option("node counts, comma-separated")] = counts_of(
        "5,9,20,50,100"
    ),
    beacons: Annotated[int, typer.Option(help="ground beacons the UAV ranges")] = 4,
    hop2_share: Annotated[float, typer.Option(help="share of the nodes in hop2")] = 1 / 3,
    hop2_hears: Annotated[int, typer.Option(help="hop1 nodes each hop2 node hears")] = 3,
    simulated: Annotated[bool, typer.Option(help="also the simulated testbed's rounds")] = True,
    seeds: Annotated[IntList, seeds_option("the simulated testbed's seeds")] = seeds_of("1-3"),
    config: CheckedConfigOpt = None,
) -> None:
    """Round latency and update rate of TrackIO's concurrent ranging (§3.3) and of plain
    pairwise TWR, and the speed-up, for topologies of growing size."""
    check_config(config)
    from fgloc.bench.protocol import format_protocol, protocol_bench

    counts = list(sizes)
    typer.echo(format_protocol(protocol_bench(counts, beacons, hop2_share, hop2_hears)))
    if simulated:
        from fgloc.bench.protocol import simulated_rounds

        typer.echo(simulated_rounds(list(seeds)))
