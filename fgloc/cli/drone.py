"""`fgloc simulate drone` and `fgloc bench drone`: a drone among four anchors at about one
height, thin typer layers over `fgloc.sim.drone` and `fgloc.bench.drone`."""

from __future__ import annotations

from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, ConfigOpt, OutOpt, check_config
from fgloc.cli.types import (
    IntList,
    RadioOpt,
    RadiosOpt,
    duration_option,
    names_option,
    seeds_of,
    seeds_option,
)


def _layouts() -> tuple[str, ...]:
    from fgloc.sim.drone import LAYOUTS

    return LAYOUTS


def _variants() -> tuple[str, ...]:
    from fgloc.bench.drone import VARIANTS

    return VARIANTS


def simulate_drone_cmd(
    out: OutOpt,
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 120.0,
    layout: Annotated[
        str, names_option(_layouts, "floor (anchors at 0.2 m), ceiling (2.6 m) or line", many=False)
    ] = "floor",
    radio: RadioOpt = "typical",
    region: Annotated[
        bool, typer.Option("--region/--no-region", help="write the room as a region record")
    ] = True,
    config: CheckedConfigOpt = None,
) -> None:
    """A drone among four anchors at about one height, each range long by its anchor's
    delay: DIR/log.jsonl, DIR/truth.jsonl, DIR/scenario.json (with the delays)."""
    check_config(config)
    from fgloc.sim.drone import DroneScenario, simulate_drone, write_drone

    scenario = DroneScenario(
        seed=seed, duration_s=duration, layout=layout, radio=radio, region=region
    )
    run = simulate_drone(scenario)
    log_path, truth_path = write_drone(run, scenario, out)
    typer.echo(f"{len(run.records)} records -> {log_path}; truth -> {truth_path}")


def bench_drone_cmd(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("117-119"),
    duration: Annotated[float, duration_option("seconds per run")] = 120.0,
    layouts: Annotated[
        str, names_option(_layouts, "floor, ceiling, line, or all")
    ] = "floor,ceiling,line",
    radio: RadiosOpt = "typical",
    variants: Annotated[
        str,
        names_option(_variants, "fgloc, huber, uncalibrated, no-region, round-by-round, or all"),
    ] = "fgloc,huber,uncalibrated,no-region,round-by-round",
    config: ConfigOpt = None,
) -> None:
    """A drone among anchors at about one height: 3-D error, height, below the floor, in95
    and ambiguity, with range biases, the mirror and the region in the graph and without."""
    from fgloc.bench.drone import drone_bench
    from fgloc.core.config import load_config
    from fgloc.world.radio import radio_names

    def chosen(text: str, choices: tuple[str, ...]) -> list[str]:
        return list(choices) if text == "all" else text.split(",")

    drone_bench(
        load_config(config),
        chosen(layouts, _layouts()),
        radio_names(radio),
        list(seeds),
        chosen(variants, _variants()),
        duration,
        typer.echo,
    )
