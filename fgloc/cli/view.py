"""`fgloc snapshot` (a recording's default view at a time, as a PNG) and `fgloc bench rerun`
(recording size and viewer open time, against the row-by-row baseline): thin typer layers
over `fgloc.viz.snapshot` and `fgloc.bench.rerun`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgloc.core.errors import ConfigError


def snapshot_cmd(
    recording: Annotated[
        Path, typer.Argument(metavar="RECORDING", help="a Rerun recording (.rrd) fgloc wrote")
    ],
    at: Annotated[float, typer.Option("--at", help="log time to show, s")],
    out: Annotated[Path, typer.Option("--out", help="the PNG to write")],
    view: Annotated[
        str | None, typer.Option(help="only the view whose name starts with this (e.g. world)")
    ] = None,
    size: Annotated[str, typer.Option(help="viewer size WIDTHxHEIGHT, logical points")] = (
        "1920x1080"
    ),
) -> None:
    """The default view of a recording at time T, as a PNG for a report: Rerun's viewer,
    headless (software Vulkan is enough: Debian's mesa-vulkan-drivers), on 127.0.0.1 only."""
    from fgloc.io.outputs import owned_file
    from fgloc.viz.snapshot import snapshot

    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError as err:
        raise ConfigError(f"--size is WIDTHxHEIGHT, not {size!r}") from err
    with owned_file(out, [recording]):  # fgloc's earlier PNG replaced; a user's file refused
        timeline = snapshot(recording, at, out, view, (width, height))
    typer.echo(f"{out}: {recording} at {timeline.name} = {at:g} s")


def bench_rerun_cmd(
    demo_s: Annotated[float, typer.Option("--demo-s", help="online demo, s (0 skips)")] = 120.0,
    batch_minutes: Annotated[
        float, typer.Option("--batch-minutes", help="smoothed log, minutes (0 skips)")
    ] = 10.0,
    hours: Annotated[float, typer.Option(help="a long batch recording, hours (0 skips)")] = 2.0,
    seed: int = 1,
    config: Annotated[Path | None, typer.Option("--config", help="YAML overrides")] = None,
) -> None:
    """Recording size, chunks against `rerun rrd stats`' lower bound, and the headless
    viewer's time to open and paint, for the v2 view and the row-by-row baseline."""
    from fgloc.bench.rerun import format_rerun, rerun_bench
    from fgloc.core.config import load_config

    rows = rerun_bench(load_config(config), demo_s, batch_minutes, hours, seed, typer.echo)
    typer.echo(format_rerun(rows))
