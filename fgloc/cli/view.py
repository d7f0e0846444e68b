"""`fgloc snapshot` (a recording's default view at a time, as a PNG) and `fgloc bench rerun`
(recording size and viewer open time, against the row-by-row baseline): thin typer layers
over `fgloc.viz.snapshot` and `fgloc.bench.rerun`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, check_config, out_file
from fgloc.cli.types import IntList, seeds_of, seeds_option
from fgloc.core.errors import ConfigError

SNAPSHOT_NAME = "snapshot.png"


def snapshot_cmd(
    recording: Annotated[
        Path, typer.Argument(metavar="RECORDING", help="a Rerun recording (.rrd) fgloc wrote")
    ],
    at: Annotated[float, typer.Option("--at-s", help="log time to show, s")],
    out: Annotated[Path, typer.Option("--out", help=f"output folder: DIR/{SNAPSHOT_NAME}")],
    view: Annotated[
        str | None, typer.Option(help="only the view whose name starts with this (e.g. world)")
    ] = None,
    size: Annotated[str, typer.Option(help="viewer size WIDTHxHEIGHT, logical points")] = (
        "1920x1080"
    ),
    config: CheckedConfigOpt = None,
) -> None:
    """The default view of a recording at time T, as a PNG for a report (DIR/snapshot.png;
    `--out FILE.png` names the file instead): Rerun's viewer,
    headless (software Vulkan is enough: Debian's mesa-vulkan-drivers), on 127.0.0.1 only."""
    check_config(config)
    from fgloc.viz.snapshot import snapshot

    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError as err:
        raise ConfigError(f"--size is WIDTHxHEIGHT, not {size!r}") from err
    with out_file(out, SNAPSHOT_NAME, [recording]) as png:
        timeline = snapshot(recording, at, png, view, (width, height))
    typer.echo(f"{png}: {recording} at {timeline.name} = {at:g} s")


def bench_rerun_cmd(
    demo_s: Annotated[float, typer.Option("--demo-s", help="online demo, s (0 skips)")] = 120.0,
    batch_s: Annotated[
        float, typer.Option("--batch-s", help="smoothed log, s (0 skips)", min=0)
    ] = 600.0,
    long_s: Annotated[
        float, typer.Option("--long-s", help="a long batch recording, s (0 skips)", min=0)
    ] = 7200.0,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1"),
    config: Annotated[Path | None, typer.Option("--config", help="YAML overrides")] = None,
) -> None:
    """Recording size, chunks against `rerun rrd stats`' lower bound, and the headless
    viewer's time to open and paint, for the v2 view and the row-by-row baseline."""
    from fgloc.bench.rerun import format_rerun, rerun_bench
    from fgloc.core.config import load_config

    cfg = load_config(config)
    for seed in seeds:
        rows = rerun_bench(cfg, demo_s, batch_s / 60.0, long_s / 3600.0, seed, typer.echo)
        typer.echo(format_rerun(rows))
