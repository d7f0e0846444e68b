"""The `fgloc` command line: a thin typer front end over library functions.

The commands live in the modules of `fgloc.cli` by what users do with them; this module puts
them on one app, grouped and ordered for `fgloc --help`, and is the entry point: typed errors
become one line and the error's exit code in one place (`main`). Heavy imports (GTSAM, Rerun)
happen inside the commands so that `--help` is instant.
"""

from __future__ import annotations

import signal
import sys

import typer

from fgloc.cli import bench, floors, live, mirror, network, protocol, run, simulate, view, virtual
from fgloc.cli.live import pin_hash_seed
from fgloc.cli.plan import plan_app
from fgloc.core.errors import FglocError, Interrupted

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])
simulate_app = typer.Typer(no_args_is_help=True, help="Write a simulated log and its truth.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print tables.")
import_app = typer.Typer(no_args_is_help=True, help="Convert public datasets to the log format.")

app.command("track")(run.track)
app.command("smooth")(run.smooth)
app.command("eval")(run.eval_cmd)
app.command("demo")(run.demo)
app.add_typer(simulate_app, name="simulate")
app.add_typer(bench_app, name="bench")
app.add_typer(import_app, name="import")
app.add_typer(plan_app, name="plan")
app.command("network")(network.network_cmd)
app.command("floors")(floors.floors_cmd)
app.command("replay")(live.replay_cmd)
app.command("emulate")(live.emulate_cmd)
app.command("snapshot")(view.snapshot_cmd)

simulate_app.command("trackio")(simulate.simulate_trackio_cmd)
simulate_app.command("pnploc")(simulate.simulate_pnploc_cmd)
simulate_app.command("locate3d")(network.simulate_locate3d_cmd)
simulate_app.command("sweep")(floors.simulate_sweep_cmd)
simulate_app.command("camera")(virtual.simulate_camera_cmd)
import_app.command("plaza")(simulate.import_plaza_cmd)

bench_app.command("trackio")(bench.bench_trackio)
bench_app.command("turns")(bench.bench_turns)
bench_app.command("pnploc")(bench.bench_pnploc)
bench_app.command("scale")(bench.bench_scale)
bench_app.command("logs")(bench.bench_logs)
bench_app.command("fuzz")(bench.bench_fuzz)
bench_app.command("memory")(bench.bench_memory)
bench_app.command("outliers")(bench.bench_outliers)
bench_app.command("chunks")(bench.bench_chunks)
bench_app.command("uav")(bench.bench_uav)
bench_app.command("virtual")(virtual.bench_virtual)
bench_app.command("locate3d")(network.bench_locate3d_cmd)
bench_app.command("protocol")(protocol.bench_protocol_cmd)
bench_app.command("multihop")(protocol.bench_multihop_cmd)
bench_app.command("serial-fuzz")(live.serial_fuzz_cmd)
bench_app.command("live")(live.bench_live_cmd)
bench_app.command("mirror")(mirror.bench_mirror_cmd)
bench_app.command("floors")(floors.bench_floors_cmd)
bench_app.command("rerun")(view.bench_rerun_cmd)


def main() -> None:
    """Entry point: typed errors become one line on stderr and the error's exit code; Ctrl-C
    and SIGTERM stop the run after its outputs are flushed (exit 130 and 143; the first
    signal starts the stop, later ones cannot cut the flush short: `fgloc.core.stops`)."""
    from fgloc.core import stops

    pin_hash_seed()  # live runs and replays: the same estimates from the same bytes
    for signum in (signal.SIGINT, signal.SIGTERM):  # SIGINT also when started in background
        signal.signal(signum, stops.on_signal)
    try:
        try:
            # typer returns (not raises) 130 on a Ctrl-C it caught
            code = app(standalone_mode=False, prog_name="fgloc")
            if isinstance(code, int) and code:
                sys.exit(code)
        except Interrupted as err:
            typer.echo(f"fgloc: {err}; the results so far are written", err=True)
            sys.exit(err.exit_code)
        except FglocError as err:
            typer.echo(f"fgloc: error: {err}", err=True)
            stopped = stops.requested()  # e.g. workers that the same Ctrl-C stopped
            sys.exit(err.exit_code if stopped is None else 128 + stopped)
        except (KeyboardInterrupt, typer.Abort):
            typer.echo("fgloc: interrupted (Ctrl-C); the results so far are written", err=True)
            sys.exit(130)
        except typer.Exit as done:
            sys.exit(done.exit_code)
        except typer.TyperException as err:  # usage errors (a bad option value): one line
            show = getattr(err, "show", None)
            if _usage_line(err) is None and callable(show):
                show()  # `fgloc` alone: the help
            else:
                typer.echo(_usage_line(err) or f"fgloc: error: {err}", err=True)
            sys.exit(int(getattr(err, "exit_code", 2)))
    finally:  # stopping, the outputs are written: a late signal must not turn the exit into
        if stops.requested() is not None:  # a kill (Python resets its own handlers at exit)
            for signum in (signal.SIGINT, signal.SIGTERM):
                signal.signal(signum, signal.SIG_IGN)


def _usage_line(err: typer.TyperException) -> str | None:
    """A usage error as one line with where to look for help; None for help shown on purpose
    (a command group given no command)."""
    ctx = getattr(err, "ctx", None)
    if ctx is None or type(err).__name__ == "NoArgsIsHelpError":
        return None
    return f"fgloc: error: {err.format_message()} (see '{ctx.command_path} --help')"


def console() -> None:
    """The `fgloc` command (and `python -m fgloc.cli.main`): `main`, and once it has returned, its
    outputs written, a late Ctrl-C or SIGTERM (one that lands while Python shuts down) can no
    longer turn the exit into a traceback or a kill. Library callers of `main` keep their own
    signal handling."""
    from fgloc.core import stops

    try:
        try:
            main()
        finally:
            stops.finish()
    except Interrupted as err:  # a signal as main returned: its outputs are whole
        stops.finish()
        sys.exit(err.exit_code)


if __name__ == "__main__":
    console()
