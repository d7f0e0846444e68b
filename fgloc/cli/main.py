"""The `fgloc` command line: a thin typer front end over library functions.

The commands live in the modules of `fgloc.cli` by what users do with them; this module puts
them on one app, grouped and ordered for `fgloc --help`, and is the entry point: typed errors
become one line and the error's exit code in one place (`main`). Heavy imports (GTSAM, Rerun)
happen inside the commands so that `--help` is instant.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import typer
from rich.markup import escape
from typer.core import TyperGroup

from fgloc.cli import (
    bench,
    drone,
    floors,
    live,
    mirror,
    network,
    protocol,
    rosbag,
    run,
    simulate,
    survey,
    view,
    virtual,
)
from fgloc.cli.plan import plan_app
from fgloc.cli.spellings import modern
from fgloc.core.errors import FglocError, Interrupted

TRACK = "Track, smooth and score a log"
ANALYSE = "Simulate, plan and analyse"
BENCH = "Benchmarks"
DEVICES = "Live devices and recordings"


class OrderedGroup(TyperGroup):
    """`fgloc --help` lists the commands by what users do (typer lists a group's commands
    before its sub-groups, whatever the order they were added in)."""

    ORDER = (
        *("track", "smooth", "eval", "demo"),
        *("simulate", "import", "plan", "network", "floors", "survey"),
        "bench",
        *("replay", "emulate", "snapshot"),
    )

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        """The usage lines read `fgloc track ...` however the app is started (`python -m
        fgloc.cli.main`, a test), not `python -m ...`."""
        name = prog_name or "fgloc"
        return super().main(args, name, complete_var, standalone_mode, windows_expand_args, **extra)

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        """The old spellings of options still taken (`fgloc.cli.spellings`)."""
        return super().parse_args(ctx, modern(list(args)))

    def list_commands(self, ctx: Any) -> list[str]:
        names = super().list_commands(ctx)
        rank = {name: i for i, name in enumerate(self.ORDER)}
        return sorted(names, key=lambda name: rank.get(name, len(rank)))


app = typer.Typer(
    name="fgloc",
    add_completion=False,
    no_args_is_help=True,
    help=__doc__.splitlines()[0],
    cls=OrderedGroup,
)
simulate_app = typer.Typer(no_args_is_help=True, help="Write a simulated log and its truth.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print tables.")
import_app = typer.Typer(no_args_is_help=True, help="Convert public datasets to the log format.")


def short_help(command: Callable[..., Any]) -> str:
    """The first clause of a command's docstring (up to a colon, semicolon or full stop
    outside brackets), for its row in its group's list; the whole docstring is its --help."""
    text = " ".join((command.__doc__ or "").split())
    depth = 0
    for i, char in enumerate(text):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth == 0 and char in ":;." and text[i + 1 : i + 2] in (" ", ""):
            text = text[:i]
            break
    return escape(text)


def add(
    group: typer.Typer, name: str, command: Callable[..., Any], panel: str | None = None
) -> None:
    """`command` as `name` in `group`, listed under `panel` (a heading of the group's help)."""
    group.command(name, short_help=short_help(command), rich_help_panel=panel)(command)


add(app, "track", run.track, TRACK)
add(app, "smooth", run.smooth, TRACK)
add(app, "eval", run.eval_cmd, TRACK)
add(app, "demo", run.demo, TRACK)
app.add_typer(simulate_app, name="simulate", rich_help_panel=ANALYSE)
app.add_typer(import_app, name="import", rich_help_panel=ANALYSE)
app.add_typer(plan_app, name="plan", rich_help_panel=ANALYSE)
add(app, "network", network.network_cmd, ANALYSE)
add(app, "floors", floors.floors_cmd, ANALYSE)
add(app, "survey", survey.survey_cmd, ANALYSE)
app.add_typer(bench_app, name="bench", rich_help_panel=BENCH)
add(app, "replay", live.replay_cmd, DEVICES)
add(app, "emulate", live.emulate_cmd, DEVICES)
add(app, "snapshot", view.snapshot_cmd, DEVICES)

add(simulate_app, "trackio", simulate.simulate_trackio_cmd)
add(simulate_app, "pnploc", simulate.simulate_pnploc_cmd)
add(simulate_app, "locate3d", network.simulate_locate3d_cmd)
add(simulate_app, "sweep", floors.simulate_sweep_cmd)
add(simulate_app, "camera", virtual.simulate_camera_cmd)
add(simulate_app, "drone", drone.simulate_drone_cmd)
add(import_app, "plaza", simulate.import_plaza_cmd)
add(import_app, "lias", simulate.import_lias_cmd)
add(import_app, "rosbag", rosbag.import_rosbag_cmd)

ACCURACY, SPEED, ROBUST = "Accuracy", "Speed and scale", "Robustness"
add(bench_app, "trackio", bench.bench_trackio, ACCURACY)
add(bench_app, "pnploc", bench.bench_pnploc, ACCURACY)
add(bench_app, "locate3d", network.bench_locate3d_cmd, ACCURACY)
add(bench_app, "turns", bench.bench_turns, ACCURACY)
add(bench_app, "mirror", mirror.bench_mirror_cmd, ACCURACY)
add(bench_app, "multihop", protocol.bench_multihop_cmd, ACCURACY)
add(bench_app, "floors", floors.bench_floors_cmd, ACCURACY)
add(bench_app, "virtual", virtual.bench_virtual, ACCURACY)
add(bench_app, "uav", bench.bench_uav, ACCURACY)
add(bench_app, "badinput", bench.bench_badinput, ACCURACY)
add(bench_app, "kept", bench.bench_kept, ACCURACY)
add(bench_app, "survey", survey.bench_survey_cmd, ACCURACY)
add(bench_app, "plaza", bench.bench_plaza, ACCURACY)
add(bench_app, "lias", bench.bench_lias, ACCURACY)
add(bench_app, "drone", drone.bench_drone_cmd, ACCURACY)
add(bench_app, "outliers", bench.bench_outliers, ACCURACY)
add(bench_app, "scale", bench.bench_scale, SPEED)
add(bench_app, "speed", bench.bench_speed, SPEED)
add(bench_app, "chunks", bench.bench_chunks, SPEED)
add(bench_app, "logs", bench.bench_logs, SPEED)
add(bench_app, "protocol", protocol.bench_protocol_cmd, SPEED)
add(bench_app, "memory", bench.bench_memory, SPEED)
add(bench_app, "rerun", view.bench_rerun_cmd, SPEED)
add(bench_app, "live", live.bench_live_cmd, SPEED)
add(bench_app, "fuzz", bench.bench_fuzz, ROBUST)
add(bench_app, "serial-fuzz", live.serial_fuzz_cmd, ROBUST)


def main() -> None:
    """Entry point: typed errors become one line on stderr and the error's exit code; Ctrl-C
    and SIGTERM stop the run after its outputs are flushed (exit 130 and 143; the first
    signal starts the stop, later ones cannot cut the flush short: `fgloc.core.stops`)."""
    from fgloc.core import stops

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
