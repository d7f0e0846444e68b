"""`fgloc bench mirror`: the flight line's mirror ambiguity, resolved by a region record or by
the sequential test as the UAV's path bends; a thin typer layer over `fgloc.bench.mirror`.
`fgloc.cli.main` puts it on the app."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgloc.cli.types import IntList, RadiosOpt, duration_option, seeds_of, seeds_option


def bench_mirror_cmd(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 40.0,
    radio: RadiosOpt = "all",
    config: Annotated[Path | None, typer.Option("--config", help="YAML overrides")] = None,
) -> None:
    """The flight line's mirror ambiguity, resolved or not. STRAIGHT flight with the
    building's region, STRAIGHT and WAVY without: nodes on the
    wrong side of the flight line, the hop1 nodes' error and consistency, when they entered,
    and what decided between the mirror hypotheses."""
    from fgloc.bench.mirror import format_mirror, mirror_bench
    from fgloc.core.config import load_config
    from fgloc.world.radio import radio_names

    seed_list = list(seeds)
    rows = mirror_bench(seed_list, duration, radio_names(radio), load_config(config))
    typer.echo(format_mirror(rows, seed_list, duration))
