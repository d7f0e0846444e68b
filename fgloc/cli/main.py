"""The `fgloc` command line: a thin typer front end over library functions.

Heavy imports (GTSAM, Rerun) happen inside the commands so that `--help` is instant; typed
errors become one line and an exit code in one place (`main`).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer
from pydantic import ValidationError

from fgloc.cli.floors import register as register_floors
from fgloc.cli.live import ProtocolOpt, is_live, pin_hash_seed, track_sources
from fgloc.cli.live import register as register_live
from fgloc.cli.mirror import register as register_mirror
from fgloc.cli.network import register as register_network
from fgloc.cli.plan import plan_app
from fgloc.cli.protocol import register as register_protocol
from fgloc.cli.types import (
    IntList,
    counts_of,
    counts_option,
    duration_option,
    live_duration_option,
    scenario_from,
    seeds_of,
    seeds_option,
)
from fgloc.cli.view import register as register_view
from fgloc.cli.virtual import register as register_virtual
from fgloc.core.errors import ConfigError, FglocError, Interrupted, OutputError, VisualiserError
from fgloc.core.records import Truth
from fgloc.eval.align import ALIGN_HELP, AlignMode
from fgloc.viz.base import RerunMode

if TYPE_CHECKING:
    from fgloc.core.config import EstimatorConfig
    from fgloc.estimator.chunked import ChunkMap
    from fgloc.pipeline.distributed import Engine

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])
simulate_app = typer.Typer(no_args_is_help=True, help="Write a simulated log and its truth.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print tables.")
app.add_typer(simulate_app, name="simulate")
import_app = typer.Typer(no_args_is_help=True, help="Convert public datasets to the log format.")
app.add_typer(bench_app, name="bench")
app.add_typer(import_app, name="import")
app.add_typer(plan_app, name="plan")
register_virtual(app)
register_network(app)
register_protocol(app)
register_live(app, bench_app)
register_mirror(app)
register_floors(app)
register_view(app)


ConfigOpt = Annotated[Path | None, typer.Option("--config", help="YAML overrides")]
StrictOpt = Annotated[bool, typer.Option("--strict", help="the first bad line is an error")]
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


def _visualiser(mode: RerunMode, path: Path | None, url: str, out: Path, port: int = 9876):  # type: ignore[no-untyped-def]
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


def _declare_inputs(ctx: typer.Context, *paths: Path | str | None) -> None:
    """The command's input files, which no output folder it opens may replace (until the
    command ends)."""
    from fgloc.io.folder import declare_inputs

    declare_inputs(*paths)
    ctx.call_on_close(declare_inputs)


def _truth(path: Path | None) -> list[Truth]:
    if path is None:
        return []
    from fgloc.io.logformat import read_log

    records, _ = read_log(path)
    return [r for r in records if isinstance(r, Truth)]


REPORT_NODES = 20  # nodes not tracking named in a run's summary; status.json has them all


def _report_run(summary, out: Path) -> None:  # type: ignore[no-untyped-def]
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


@simulate_app.command("trackio")
def simulate_trackio_cmd(
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 120.0,
    uav_path: Annotated[str, typer.Option(help="wavy or straight")] = "wavy",
    uav_speed: Annotated[float, typer.Option(help="m/s")] = 5.0,
    walk_speed: Annotated[float, typer.Option(help="m/s")] = 1.3,
    hop1_static: int = 3,
    hop1_walking: int = 3,
    hop2_static: int = 2,
    hop2_walking: int = 1,
    hop3_static: Annotated[int, typer.Option(help="nodes in the annex only hop2 reaches")] = 0,
    hop3_walking: int = 0,
    uavs: Annotated[int, typer.Option(help="UAVs, one per face: south, east, north, west")] = 1,
    ranging: Annotated[
        str, typer.Option(help="protocol (TrackIO's concurrent rounds) or fixed (6 Hz)")
    ] = "protocol",
    radio: Annotated[str, typer.Option(help="noise profile: clean, typical or harsh")] = "typical",
    t0: Annotated[float, typer.Option("--t0", help="the log clock's start, s (any epoch)")] = 0.0,
    nodes: Annotated[
        int | None,
        typer.Option(
            help="a testbed of this many indoor nodes (the groups' mix kept, 18 a floor, "
            "one UAV a floor); replaces the four group counts",
            min=1,
            max=10_000,
        ),
    ] = None,
    region: Annotated[
        bool, typer.Option("--region", help="write the building's footprint as a region record")
    ] = False,
) -> None:
    """The TrackIO testbed: DIR/log.jsonl, DIR/truth.jsonl, DIR/scenario.json and
    DIR/labels.jsonl (which ranges were NLOS or outliers; never in the log)."""
    from fgloc.sim.trackio import (
        TrackioScenario,
        scaled_scenario,
        simulate_trackio,
        write_simulation,
    )
    from fgloc.world.radio import radio_profile

    radio_profile(radio)  # an unknown name is a ConfigError (exit 2), not a traceback

    common: dict[str, object] = dict(
        seed=seed,
        duration_s=duration,
        uav_path=uav_path,
        uav_speed_mps=uav_speed,
        walk_speed_mps=walk_speed,
        radio=radio,
        t0_s=t0,
        region=region,
        uavs=uavs,
        ranging=ranging,
    )
    groups = dict(
        n_hop1_static=hop1_static,
        n_hop1_walking=hop1_walking,
        n_hop2_static=hop2_static,
        n_hop2_walking=hop2_walking,
        n_hop3_static=hop3_static,
        n_hop3_walking=hop3_walking,
    )
    try:
        if nodes is not None:
            sc = scaled_scenario(nodes, **common)
        else:
            sc = TrackioScenario.model_validate(common | groups)
    except ValidationError as exc:  # a bad option value: one line, exit code 2
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"simulate trackio: {where}: {err['msg']}") from exc
    sim = simulate_trackio(sc)
    log_path, truth_path = write_simulation(sim, out)
    typer.echo(f"{len(sim.records)} records -> {log_path}; truth -> {truth_path}")


@simulate_app.command("pnploc")
def simulate_pnploc_cmd(
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    space: Annotated[str, typer.Option(help="atrium, building-l or building-k")] = "building-k",
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 60.0,
    walking: Annotated[int, typer.Option(help="walking tags", min=0)] = 1,
    static: Annotated[int, typer.Option(help="static tags", min=0)] = 2,
    radio: Annotated[str, typer.Option(help="noise profile: clean, typical or harsh")] = "typical",
    clock_ppm: Annotated[float, typer.Option(help="largest clock drift of a device")] = 20.0,
    slot_ms: Annotated[float, typer.Option(help="TDMA slot of the anchors' schedule")] = 2.0,
    t0: Annotated[float, typer.Option("--t0", help="the log clock's start, s (any epoch)")] = 0.0,
) -> None:
    """A PnPLoc deployment: DIR/log.jsonl (overheard TWR intervals), DIR/tdoa.jsonl (the
    TDoAs a tag computes from them), DIR/truth.jsonl, DIR/scenario.json, DIR/schedule.json."""
    from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc, write_pnploc
    from fgloc.world.radio import radio_profile
    from fgloc.world.spaces import space_named

    radio_profile(radio)
    space_named(space)
    sc = scenario_from(
        PnplocScenario,
        dict(
            seed=seed,
            space=space,
            duration_s=duration,
            n_walking=walking,
            n_static=static,
            radio=radio,
            clock_ppm=clock_ppm,
            slot_s=slot_ms * 1e-3,
            t0_s=t0,
        ),
        "simulate pnploc",
    )
    sim = simulate_pnploc(sc)
    log_path, tdoa_path, truth_path = write_pnploc(sim, out)
    typer.echo(
        f"{len(sim.overheard)} records -> {log_path}; {len(sim.tdoa)} -> {tdoa_path}; "
        f"truth -> {truth_path}; a round of {sim.schedule.round_s * 1e3:.0f} ms "
        f"({sim.schedule.update_hz:.1f} Hz)"
    )


@app.command()
def track(
    ctx: typer.Context,
    sources: Annotated[
        list[str],
        typer.Argument(
            help="log file (.jsonl, .jsonl.gz), device (/dev/ttyACM0), serial://DEV?baud=N "
            "or a pyserial URL (socket://HOST:PORT, rfc2217://, loop://); several are merged"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    config: ConfigOpt = None,
    strict: StrictOpt = False,
    rerun: RerunOpt = RerunMode.none,
    rerun_file: RerunFileOpt = None,
    rerun_url: RerunUrlOpt = "rerun+http://127.0.0.1:9876/proxy",
    rerun_port: RerunPortOpt = 9876,
    truth: TruthOpt = None,
    protocol: ProtocolOpt = "jsonl",
    mapping: Annotated[
        Path | None, typer.Option("--mapping", help="device IDs -> nodes (YAML or JSON)")
    ] = None,
    baud: Annotated[int, typer.Option(help="devices without ?baud=N")] = 115200,
    duration: Annotated[
        float | None, live_duration_option("live: stop after this long, s", "--duration")
    ] = None,
    until_idle: Annotated[
        float | None,
        live_duration_option("live: stop after this long without bytes", "--until-idle"),
    ] = None,
) -> None:
    """Online, causal tracking: DIR/estimates.jsonl and DIR/tum/<id>.tum appended as produced,
    DIR/status.json rewritten every few seconds. fgloc's own earlier outputs in DIR are
    removed first. Ctrl-C stops with exit code 130 after flushing everything. Devices and
    URLs are read live (`docs/live-devices.md`): every byte to DIR/capture.<n>.fgcap before
    it is parsed, the records to DIR/log.jsonl."""
    from fgloc.core.config import load_config
    from fgloc.pipeline.loop import read_records, run_online

    _declare_inputs(ctx, *sources, config, truth, mapping)
    cfg = load_config(config)
    viz = _visualiser(rerun, rerun_file, rerun_url, out, rerun_port)
    if len(sources) > 1 or protocol != "jsonl" or any(is_live(s) for s in sources):
        with _stoppable():
            track_sources(
                sources,
                out,
                protocol,
                mapping,
                baud,
                duration,
                until_idle,
                cfg,
                viz,
                _truth(truth),
            )
        return
    records, report = read_records(sources[0], strict=strict, limits=cfg.limits)
    with _stoppable():
        summary = run_online(records, cfg, report, out, viz, _truth(truth))
    _report_run(summary, out)


@app.command()
def smooth(
    ctx: typer.Context,
    logs: Annotated[list[Path], typer.Argument(help="log file(s) (.jsonl or .jsonl.gz)")],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    config: ConfigOpt = None,
    strict: StrictOpt = False,
    rerun: RerunOpt = RerunMode.none,
    rerun_file: RerunFileOpt = None,
    rerun_url: RerunUrlOpt = "rerun+http://127.0.0.1:9876/proxy",
    rerun_port: RerunPortOpt = 9876,
    truth: TruthOpt = None,
    progress: Annotated[bool, typer.Option(help="progress bar")] = True,
    chunk_s: Annotated[
        float | None, typer.Option("--chunk-s", help="smooth in chunks this long, s")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="processes for the chunks")] = None,
    engine: Annotated[
        str, typer.Option(help="several logs: local (one after the other) or ray")
    ] = "local",
    address: Annotated[
        str | None, typer.Option(help="ray: an existing cluster (default: a local Ray)")
    ] = None,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout", min=0.1, help="ray: give up connecting after, s")
    ] = 30.0,
) -> None:
    """Offline batch smoothing of a whole log: DIR/estimates.jsonl, DIR/tum/<id>.tum,
    DIR/status.json. fgloc's own earlier outputs in DIR are removed first. Ctrl-C writes the
    estimates of the data smoothed so far (no covariances) and exits with code 130.
    `--chunk-s` smooths the log in chunks (each with `batch.overlap_s` of data on either
    side), in time linear in its length, `--workers` of them side by side (with `--engine
    ray`, as Ray tasks). Several logs (or one with `--engine ray` and no chunks): each into
    DIR/<log name>/, a status per log in DIR/runs.json; a bad log is reported and the others
    finish (exit code 1 if any failed, 2 if one broke the format under --strict)."""
    from fgloc.core.config import load_config
    from fgloc.pipeline.loop import read_records, run_batch

    _declare_inputs(ctx, *logs, config, truth)
    chunking = {"chunk_s": chunk_s, "workers": workers}
    cfg = load_config(config, batch={k: v for k, v in chunking.items() if v is not None})
    if engine not in ("local", "ray"):
        raise ConfigError(f"unknown engine '{engine}': local or ray")
    chunks_on_ray = len(logs) == 1 and engine == "ray" and cfg.batch.chunk_s > 0
    if not chunks_on_ray and (len(logs) > 1 or engine == "ray"):
        _smooth_many(
            logs,
            out,
            cfg,
            "ray" if engine == "ray" else "local",
            (address, connect_timeout),
            strict,
            progress,
        )
        return
    records, report = read_records(str(logs[0]), strict=strict, limits=cfg.limits)
    viz = _visualiser(rerun, rerun_file, rerun_url, out, rerun_port)
    with _stoppable(), _chunk_map(chunks_on_ray, address, connect_timeout) as chunk_map:
        summary = run_batch(
            records, cfg, report, out, viz, _truth(truth), progress=progress, chunk_map=chunk_map
        )
    _report_run(summary, out)


@contextmanager
def _chunk_map(
    on_ray: bool, address: str | None, connect_timeout_s: float
) -> Iterator[ChunkMap | None]:
    """Where a chunked log's chunks run: as Ray tasks, or (None) in local processes."""
    if not on_ray:
        yield None
        return
    from fgloc.pipeline.distributed import ray_chunk_map

    with ray_chunk_map(address, connect_timeout_s) as chunk_map:
        yield chunk_map


def _smooth_many(
    logs: list[Path],
    out: Path,
    cfg: EstimatorConfig,
    engine: Engine,
    cluster: tuple[str | None, float],  # ray: its address (None: a local Ray), connect timeout
    strict: bool,
    progress: bool,
) -> None:
    from fgloc.pipeline.distributed import smooth_logs

    address, timeout_s = cluster
    with _stoppable():
        statuses = smooth_logs(
            logs, out, cfg, engine, address, strict, progress, connect_timeout_s=timeout_s
        )
    for st in statuses:
        typer.echo(
            f"{st.log}: {st.state}, {st.estimates} estimates, {st.bad_records} bad records, "
            f"{st.wall_s:.1f} s -> {st.out_dir}"
        )
    failed = [st for st in statuses if st.state != "finished"]
    typer.echo(
        f"{len(statuses) - len(failed)} of {len(statuses)} logs smoothed -> {out / 'runs.json'}"
    )
    if failed:
        # strict mode: a log that broke the format is exit code 2, as for one log
        bad_format = strict and any("LogFormatError" in st.state for st in failed)
        raise typer.Exit(2 if bad_format else 1)


@app.command("eval")
def eval_cmd(
    estimates: Annotated[Path, typer.Argument(help="estimates.jsonl")],
    truth: Annotated[Path, typer.Argument(help="truth.jsonl")],
    align: Annotated[AlignMode, typer.Option(help=ALIGN_HELP)] = AlignMode.none,
) -> None:
    """Median, p75 and p90 error (horizontal and 3-D) and coverage per class of node.

    With --align, each frame's fitted transform (or why it could not be fitted) comes first."""
    from fgloc.core.records import Estimate, Truth
    from fgloc.eval.align import align_estimates, format_fits
    from fgloc.eval.metrics import evaluate, format_table
    from fgloc.io.logformat import read_log

    est_records, est_report = read_log(estimates)
    truth_records, _ = read_log(truth)
    ests = [r for r in est_records if isinstance(r, Estimate)]
    truths = [r for r in truth_records if isinstance(r, Truth)]
    span = (min(r.t for r in truths), max(r.t for r in truths)) if truths else None
    if est_report.bad:
        typer.echo(est_report.summary())
    if align != AlignMode.none:
        ests, fits = align_estimates(ests, truths, align)
        typer.echo(format_fits(fits, align))
    typer.echo(format_table(evaluate(ests, truths, span)))


@bench_app.command("trackio")
def bench_trackio(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 120.0,
    batch_hours: Annotated[float, typer.Option(help="long batch run (0 skips)")] = 2.0,
    radio: Annotated[
        str, typer.Option(help="noise profile(s): clean, typical, harsh, a comma list or all")
    ] = "typical",
    config: ConfigOpt = None,
) -> None:
    """Naive multilateration, TrackIO's solver, fgloc online and batch, side by side."""
    from fgloc.bench.trackio import (
        accuracy_bench,
        format_accuracy,
        long_batch_bench,
    )
    from fgloc.core.config import load_config

    cfg = load_config(config)
    seed_list = list(seeds)
    typer.echo(f"TrackIO testbed, seeds {seeds}, {duration:.0f} s each")
    stats = accuracy_bench(seed_list, duration, cfg, log=typer.echo, radio=radio)
    typer.echo(format_accuracy(stats))
    if batch_hours > 0:
        sim_s, batch_s, n = long_batch_bench(batch_hours, cfg)
        typer.echo(
            f"batch smoothing of {batch_hours:g} h of the nine-node testbed ({n} records): "
            f"{batch_s:.1f} s (simulating it took {sim_s:.1f} s)"
        )


@bench_app.command("turns")
def bench_turns(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: Annotated[
        str, typer.Option(help="noise profile(s): clean, typical, harsh, a comma list or all")
    ] = "all",
    config: ConfigOpt = None,
) -> None:
    """Turn detection on the walking hop1 nodes: recall, false alarms per node-minute, delay,
    and the error after turns with turn handling on and off."""
    from fgloc.bench.turns import format_turns, turns_bench
    from fgloc.core.config import load_config
    from fgloc.world.radio import radio_names

    seed_list = list(seeds)
    rows = turns_bench(seed_list, duration, radio_names(radio), load_config(config))
    typer.echo(format_turns(rows, seed_list, duration))


@bench_app.command("pnploc")
def bench_pnploc(
    space: Annotated[
        str, typer.Option(help="atrium, building-l, building-k, a comma list or all")
    ] = "all",
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: Annotated[
        str, typer.Option(help="noise profile(s): clean, typical, harsh, a comma list or all")
    ] = "all",
    tags: Annotated[
        int, typer.Option(help="instead: this many tags' filters updated at the schedule's rate")
    ] = 0,
    workers: Annotated[
        IntList, counts_option("with --tags: worker counts, a comma list")
    ] = counts_of("1,2"),
    methods: Annotated[str, typer.Option(help="a comma list of the rows, or all")] = "all",
    config: ConfigOpt = None,
) -> None:
    """The paper's per-epoch LM and fgloc online, each without and with anchor selection,
    and fgloc's tag filter; with --tags, how many tags the tag filter keeps up with."""
    from fgloc.bench.pnploc import METHODS, format_pnploc, pnploc_bench
    from fgloc.core.config import load_config
    from fgloc.world.radio import radio_names
    from fgloc.world.spaces import space_names

    spaces = space_names(space)
    radio_names(radio)
    cfg = load_config(config)
    if tags:
        from fgloc.bench.pnploc import format_tag_scale, tag_scale_bench

        worker_counts = list(workers)
        typer.echo(f"{tags} tags in the atrium, {duration:.0f} s, workers {workers}")
        typer.echo(format_tag_scale(tag_scale_bench(tags, worker_counts, duration, cfg)))
        return
    typer.echo(f"PnPLoc deployments, seeds {seeds}, {duration:.0f} s each")
    rows = list(METHODS) if methods == "all" else [m.strip() for m in methods.split(",")]
    for row in rows:
        if row not in METHODS:
            raise ConfigError(f"unknown method '{row}': use {', '.join(METHODS)} or all")
    results = pnploc_bench(spaces, radio, list(seeds), duration, cfg, methods=rows, log=typer.echo)
    typer.echo(format_pnploc(results))


@bench_app.command("scale")
def bench_scale(
    nodes: Annotated[IntList, counts_option("node counts, comma separated")] = counts_of(
        "9,50,200,500,1000"
    ),
    duration: Annotated[float, duration_option("seconds of log per node count")] = 30.0,
    workers: Annotated[IntList, counts_option("decoupled: worker counts")] = counts_of("1,2"),
    joint_max: Annotated[
        int, typer.Option(help="the joint graph up to this many nodes", min=0)
    ] = 50,
    batch_duration: Annotated[float, typer.Option(help="batch log, seconds (0 skips)")] = 300.0,
    seed: int = 1,
    config: ConfigOpt = None,
) -> None:
    """Online latency, real-time factor, memory and accuracy against node count (joint graph
    and decoupled engine side by side), and batch throughput at 1..N workers."""
    from fgloc.bench.scale import (
        batch_scale_bench,
        format_batch_scale,
        format_online_scale,
        online_scale_bench,
    )
    from fgloc.core.config import load_config

    cfg = load_config(config)
    counts, worker_counts = list(nodes), list(workers)
    rows = online_scale_bench(counts, duration, cfg, worker_counts, joint_max, seed, typer.echo)
    typer.echo(format_online_scale(rows, cfg.online.round_period_s))
    if batch_duration > 0:
        batch = batch_scale_bench(batch_duration, cfg, worker_counts, seed, typer.echo)
        typer.echo(format_batch_scale(batch, cfg.batch.chunk_s or 60.0))


@bench_app.command("logs")
def bench_logs(
    count: Annotated[int, typer.Option(help="simulated logs (seeds 1..count)", min=1)] = 10,
    duration: Annotated[float, duration_option("seconds per log")] = 600.0,
    address: Annotated[str | None, typer.Option(help="ray: an existing cluster")] = None,
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", help="where the logs and outputs go")
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """Many logs smoothed one after the other and as Ray tasks, side by side (needs
    fgloc[distributed])."""
    import tempfile

    from fgloc.bench.scale import format_many_logs, many_logs_bench
    from fgloc.core.config import load_config

    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        rows = many_logs_bench(
            count, duration, load_config(config), Path(tmp), address=address, log=typer.echo
        )
    typer.echo(format_many_logs(rows, duration))


@bench_app.command("fuzz")
def bench_fuzz(
    inputs: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="mutated inputs, one mutated line each (readers: default 100000; extreme: "
            "a seeded sample, default 400 of the about 1070 there are, all if more)",
        ),
    ] = None,
    seed: int = 0,
    mode: Annotated[
        Literal["readers", "extreme"],
        typer.Option(
            help="readers: every log reader on mutated lines; extreme: extreme finite values "
            "in every numeric field through the whole track path (reader, online, batch)",
        ),
    ] = "readers",
) -> None:
    """Fuzz the log readers (or, `--mode extreme`, the track path); exit 1 on any untyped
    exception (extreme: also invalid JSON out, or a peak memory over 2x the clean run's)."""
    if mode == "extreme":
        from fgloc.bench.fuzz_extreme import DEFAULT_INPUTS, fuzz_extreme

        extreme = fuzz_extreme(inputs or DEFAULT_INPUTS, seed=seed, log=typer.echo)
        typer.echo(extreme.summary())
        if not extreme.passed:
            raise typer.Exit(1)
        return
    from fgloc.bench.fuzz import fuzz_log_reader

    report = fuzz_log_reader(inputs or 100_000, seed=seed)
    typer.echo(report.summary())
    if report.untyped or report.invariant:
        raise typer.Exit(1)


@bench_app.command("memory")
def bench_memory(
    short_min: Annotated[float, typer.Option(help="short log, minutes")] = 10.0,
    long_min: Annotated[float, typer.Option(help="long log, minutes")] = 120.0,
    seed: int = 7,
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", help="where the temporary logs go")
    ] = None,
) -> None:
    """Peak RSS of `fgloc track` over a short and a long simulated log (goal: within 10 %)."""
    from fgloc.bench.reliability import format_memory, memory_bench

    result = memory_bench((60.0 * short_min, 60.0 * long_min), seed, work_dir, log=typer.echo)
    typer.echo(format_memory(result))


@bench_app.command("outliers")
def bench_outliers(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-3"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: Annotated[str, typer.Option(help="noise profile: clean, typical or harsh")] = "typical",
    share: Annotated[float, typer.Option(help="share of ranges that are gross outliers")] = 0.05,
    config: ConfigOpt = None,
) -> None:
    """Online and batch error with the profile's outliers and with a share of +3..20 m ones."""
    from fgloc.bench.reliability import format_outliers, outlier_bench
    from fgloc.core.config import load_config

    cfg = load_config(config)
    result = outlier_bench(list(seeds), duration, cfg, radio, share, log=typer.echo)
    typer.echo(format_outliers(result))


@bench_app.command("chunks")
def bench_chunks(
    duration: Annotated[float, duration_option("seconds of log")] = 300.0,
    seed: Annotated[int, typer.Option()] = 4,
    radio: Annotated[str, typer.Option(help="noise profile: clean, typical or harsh")] = "typical",
    chunk_s: Annotated[float, typer.Option("--chunk-s", help="chunk length, s")] = 60.0,
    overlap_s: Annotated[float, typer.Option("--overlap-s", help="data either side, s")] = 20.0,
    workers: Annotated[IntList, counts_option("worker counts, comma separated")] = counts_of("1,2"),
    whole: Annotated[bool, typer.Option(help="also smooth the whole log at once")] = True,
    config: ConfigOpt = None,
) -> None:
    """The batch smoother whole and in chunks, side by side: time and accuracy per class."""
    from fgloc.bench.chunks import chunk_bench, format_chunks
    from fgloc.core.config import load_config

    counts = list(workers)
    rows = chunk_bench(
        duration, seed, radio, chunk_s, overlap_s, counts, load_config(config), whole, typer.echo
    )
    typer.echo(format_chunks(rows, chunk_s, overlap_s))


@bench_app.command("uav")
def bench_uav(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: Annotated[str, typer.Option(help="noise profile: clean, typical or harsh")] = "harsh",
    tau_s: Annotated[float, typer.Option("--tau-s", help="Gauss-Markov time, s")] = 30.0,
    config: ConfigOpt = None,
) -> None:
    """The UAV alone (beacons and GPS): GPS error as a random walk vs Gauss-Markov."""
    from fgloc.bench.uav import format_uav, uav_bench
    from fgloc.core.config import load_config

    rows = uav_bench(list(seeds), duration, radio, tau_s, load_config(config), typer.echo)
    typer.echo(format_uav(rows, radio))


@import_app.command("plaza")
def import_plaza_cmd(
    name: Annotated[str, typer.Argument(help="plaza1 or plaza2")],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="folder of Plaza*_DR/_TD/.mat (gtsam's)")
    ] = None,
) -> None:
    """The Plaza range-only datasets shipped in gtsam's Data folder: DIR/log.jsonl.gz (anchors,
    ranges, odometry) and DIR/truth.jsonl.gz (for scoring only)."""
    from fgloc.io.plaza import import_plaza

    typer.echo(import_plaza(name, out, data_dir).summary())


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("fgloc-demo"),
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 120.0,
    rerun: RerunOpt = RerunMode.save,
) -> None:
    """The main job on the built-in default: simulate the TrackIO testbed, track it online,
    print the accuracy table and write a Rerun recording (DIR/recording.rrd)."""
    from fgloc.core.config import load_config
    from fgloc.eval.metrics import evaluate, format_table
    from fgloc.io.logformat import ReadReport
    from fgloc.pipeline.loop import run_online
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio, write_simulation

    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration))
    log_path, _ = write_simulation(sim, out)
    viz = _visualiser(rerun, out / "recording.rrd", "rerun+http://127.0.0.1:9876/proxy", out)
    report = ReadReport(str(log_path), lines=len(sim.records), records=len(sim.records))
    summary = run_online(
        sim.records, load_config(), report, out, viz, sim.truth, keep_estimates=True
    )
    _report_run(summary, out)
    span = (sim.scenario.t0_s, sim.scenario.t0_s + duration)
    typer.echo(format_table(evaluate(summary.estimates, sim.truth, span)))
    if rerun == RerunMode.save:
        rrd = out / "recording.rrd"
        typer.echo(f"Rerun recording -> {rrd} (open with: rerun {rrd})")
        typer.echo(f"a picture of it: fgloc snapshot {rrd} --at 60 --out view.png")


@contextmanager
def _stoppable() -> Iterator[None]:
    """Ctrl-C inside a command becomes the typed stop (one line, exit 130), after the
    pipeline's `finally` blocks have flushed the outputs."""
    try:
        yield
    except KeyboardInterrupt as err:
        raise Interrupted("interrupted (Ctrl-C)", signal.SIGINT) from err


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
