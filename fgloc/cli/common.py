"""What the command modules share: the options every command spells the same way, the run's
view, its declared inputs, the run report and the typed stop on Ctrl-C.

Each module that registers commands imports this (never `fgloc.cli.main`, which imports the
modules and puts their commands on one app)."""

from __future__ import annotations

import signal
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from fgloc.core.errors import Interrupted, OutputError, VisualiserError
from fgloc.viz.base import RerunMode

if TYPE_CHECKING:
    from fgloc.core.records import Truth

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="YAML overrides of the estimator configuration"),
]
CheckedConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config",
        help="YAML configuration, checked: this command has nothing in it to configure, "
        "but takes the file the others do",
    ),
]
StrictOpt = Annotated[bool, typer.Option("--strict", help="the first bad line is an error")]
OutOpt = Annotated[Path, typer.Option("--out", help="output folder")]
RerunOpt = Annotated[
    RerunMode,
    typer.Option(
        "--rerun",
        help="show the run in Rerun: spawn (a viewer on this display), save (to --rerun-file), "
        "connect (to the viewer at --rerun-url), serve (a gRPC server for viewers to connect "
        "to, bound to 127.0.0.1 only, at --rerun-port). Spawned viewers and servers bind to "
        "127.0.0.1 only. A view that cannot be opened is one line, and the run goes on.",
    ),
]
RerunFileOpt = Annotated[
    Path | None, typer.Option("--rerun-file", help="recording for --rerun save")
]
RerunUrlOpt = Annotated[str, typer.Option("--rerun-url", help="viewer for --rerun connect")]
RerunPortOpt = Annotated[
    int,
    typer.Option("--rerun-port", help="127.0.0.1 port for --rerun serve and spawn (0: a free one)"),
]
TruthOpt = Annotated[Path | None, typer.Option("--truth", help="truth file to show in the viewer")]
RERUN_URL = "rerun+http://127.0.0.1:9876/proxy"
REPORT_NODES = 20  # nodes not tracking named in a run's summary; status.json has them all


def check_config(path: Path | None) -> None:
    """A `--config` file validated (a typo is a ConfigError, exit 2), for a command that
    takes the shared configuration but has nothing in it to configure."""
    if path is not None:
        from fgloc.core.config import load_config

        load_config(path)


def visualiser(mode: RerunMode, path: Path | None, url: str, out: Path, port: int = 9876) -> Any:
    """The run's view; a view that cannot be opened is one line on stderr, and the run goes
    on without it."""
    from fgloc.viz.base import NullVisualiser

    if mode == RerunMode.none:
        return NullVisualiser()
    from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser

    if mode == RerunMode.save and path in (None, out / "recording.rrd"):
        from fgloc.io.outputs import claim_recording

        path = claim_recording(out)  # the run's own folder, held until the run ends
    try:
        if mode == RerunMode.save and path is not None and path != out / "recording.rrd":
            from fgloc.io.outputs import claim_file

            claim_file(path)  # the user's name: fgloc's earlier file replaced, theirs refused
        return RerunVisualiser(RerunTarget(mode.value, str(path) if path else None, url, port))
    except (VisualiserError, OutputError) as err:  # (no such folder: the run goes on)
        typer.echo(f"fgloc: rerun: {err}; the run goes on without the view", err=True)
        return NullVisualiser()


def declare_inputs(ctx: typer.Context, *paths: Path | str | None) -> None:
    """The command's input files, which no output folder it opens may replace (until the
    command ends)."""
    from fgloc.io.folder import declare_inputs as declare

    declare(*paths)
    ctx.call_on_close(declare)


def truth_of(path: Path | None) -> list[Truth]:
    """The truth records of `--truth` (none without one)."""
    if path is None:
        return []
    from fgloc.core.records import Truth
    from fgloc.io.logformat import read_log

    records, _ = read_log(path)
    return [r for r in records if isinstance(r, Truth)]


def report_run(summary: Any, out: Path) -> None:
    """A tracking or smoothing run's summary: the read report, rounds and update latency,
    the nodes not tracking and why, the warnings and where the estimates went."""
    import numpy as np

    typer.echo(summary.report.summary())
    lat = np.asarray(summary.latencies_s.values) * 1e3
    if len(lat):
        typer.echo(
            f"{summary.rounds} rounds in {summary.wall_s:.1f} s; update p50 "
            f"{np.percentile(lat, 50):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms"
        )
    else:
        typer.echo(f"{summary.rounds} rounds in {summary.wall_s:.1f} s")
    others = [st for st in summary.status if st.state not in ("tracking", "anchor")]
    for st in others[:REPORT_NODES]:
        typer.echo(f"  {st.node_id}: {st.state}: {st.reason}")
    if len(others) > REPORT_NODES:  # 10,000 junk ids are not 10,000 lines
        typer.echo(f"  ... and {len(others) - REPORT_NODES:,} more not tracking (status.json)")
    for warning in summary.warnings:
        typer.echo(f"  warning: {warning}")
    typer.echo(f"{summary.n_estimates} estimates -> {out / 'estimates.jsonl'}, {out / 'tum'}")


@contextmanager
def out_file(out: Path, name: str, inputs: Sequence[Path | str] = ()) -> Iterator[Path]:
    """The one file a command writes, `name` in the folder `--out DIR` (made if missing, held
    and listed in its manifest: fgloc's earlier one replaced, a user's file there refused)
    while the block writes it. The spelling before `--out` was always a folder, `--out FILE`
    with `name`'s suffix, still names the file itself, and so does a FILE that is there and
    is not a folder (refused unless fgloc wrote it: an input, a user's file)."""
    from fgloc.io.names import Product
    from fgloc.io.outputs import output_folder, owned_file

    if (out.suffix == Path(name).suffix or out.exists()) and not out.is_dir():
        with owned_file(out, inputs) as path:
            yield path
        return
    product = Product(f"file {name}", (name,))
    with output_folder(out, [product], inputs) as folder:
        folder.add(name, product.group)
        yield out / name


@contextmanager
def stoppable() -> Iterator[None]:
    """Ctrl-C inside a command becomes the typed stop (one line, exit 130), after the
    pipeline's `finally` blocks have flushed the outputs."""
    try:
        yield
    except KeyboardInterrupt as err:
        raise Interrupted("interrupted (Ctrl-C)", signal.SIGINT) from err
