"""`fgloc bench protocol`: TrackIO's concurrent ranging against pairwise two-way ranging, a thin
typer layer over `fgloc.bench_protocol`. `fgloc.cli` calls `register(app)` once, after it has
mounted its `bench` group."""

from __future__ import annotations

from typing import Annotated

import typer

from fgloc.cli_virtual import command_group
from fgloc.errors import ConfigError


def register(app: typer.Typer) -> None:
    command_group(app, "bench").command("protocol")(bench_protocol_cmd)


def bench_protocol_cmd(
    sizes: Annotated[str, typer.Option(help="node counts, comma-separated")] = "5,9,20,50,100",
    beacons: Annotated[int, typer.Option(help="ground beacons the UAV ranges")] = 4,
    hop2_share: Annotated[float, typer.Option(help="share of the nodes in hop2")] = 1 / 3,
    hop2_hears: Annotated[int, typer.Option(help="hop1 nodes each hop2 node hears")] = 3,
) -> None:
    """Round latency and update rate of TrackIO's concurrent ranging (§3.3) and of plain
    pairwise TWR, and the speed-up, for topologies of growing size."""
    from fgloc.bench_protocol import format_protocol, protocol_bench

    try:
        counts = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError as exc:
        raise ConfigError(f"--sizes must be integers separated by commas, not {sizes!r}") from exc
    typer.echo(format_protocol(protocol_bench(counts, beacons, hop2_share, hop2_hears)))
