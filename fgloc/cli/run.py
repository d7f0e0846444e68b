"""`fgloc track`, `fgloc smooth`, `fgloc eval` and `fgloc demo`: the main job (a log in,
estimates out, scored against truth), a thin typer layer over `fgloc.pipeline`."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from fgloc.cli.common import (
    RERUN_URL,
    CheckedConfigOpt,
    ConfigOpt,
    OutOpt,
    RerunFileOpt,
    RerunOpt,
    RerunPortOpt,
    RerunUrlOpt,
    StrictOpt,
    TruthOpt,
    check_config,
    declare_inputs,
    report_run,
    stoppable,
    truth_of,
    visualiser,
)
from fgloc.cli.live import is_live, track_sources
from fgloc.cli.types import ProtocolOpt, duration_option, live_duration_option
from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.eval.align import ALIGN_HELP, AlignMode
from fgloc.viz.base import RerunMode

if TYPE_CHECKING:
    from fgloc.core.config import EstimatorConfig
    from fgloc.core.records import Record
    from fgloc.estimator.chunked import ChunkMap
    from fgloc.io.geo import GeoFrame, GeoTracks
    from fgloc.pipeline.distributed import Engine


def track(
    ctx: typer.Context,
    sources: Annotated[
        list[str],
        typer.Argument(
            metavar="SOURCE",
            help="log file (.jsonl, .jsonl.gz), device (/dev/ttyACM0), serial://DEV?baud=N "
            "or a pyserial URL (socket://HOST:PORT, rfc2217://, loop://); several are merged",
        ),
    ],
    out: OutOpt,
    config: ConfigOpt = None,
    strict: StrictOpt = False,
    rerun: RerunOpt = RerunMode.none,
    rerun_file: RerunFileOpt = None,
    rerun_url: RerunUrlOpt = RERUN_URL,
    rerun_port: RerunPortOpt = 9876,
    truth: TruthOpt = None,
    protocol: ProtocolOpt = "jsonl",
    mapping: Annotated[
        Path | None, typer.Option("--mapping", help="device IDs -> nodes (YAML or JSON)")
    ] = None,
    baud: Annotated[int, typer.Option(help="devices without ?baud=N")] = 115200,
    duration: Annotated[
        float | None, live_duration_option("live: stop after this long, s", "--duration-s")
    ] = None,
    until_idle: Annotated[
        float | None,
        live_duration_option("live: stop after this long without bytes", "--until-idle-s"),
    ] = None,
    anchors: AnchorsOpt = None,
    origin: OriginOpt = None,
    wgs84: Wgs84Opt = False,
) -> None:
    """Online, causal tracking: DIR/estimates.jsonl and DIR/tum/<id>.tum appended as produced,
    DIR/status.json rewritten every few seconds. fgloc's own earlier outputs in DIR are
    removed first. Ctrl-C stops with exit code 130 after flushing everything. Devices and
    URLs are read live (`docs/live-devices.md`): every byte to DIR/capture.<n>.fgcap before
    it is parsed, the records to DIR/log.jsonl."""
    from fgloc.core.config import load_config
    from fgloc.io.geo import GeoTracks, parse_origin
    from fgloc.pipeline.loop import read_records, run_online

    declare_inputs(ctx, *sources, config, truth, mapping, anchors)
    cfg = load_config(config)
    if (anchors is not None or origin is not None or wgs84) and (
        len(sources) > 1 or protocol != "jsonl" or any(is_live(s) for s in sources)
    ):
        raise ConfigError("--anchors, --origin and --wgs84 take one log file, not live devices")
    lla = parse_origin(origin) if origin is not None else None
    if len(sources) > 1 or protocol != "jsonl" or any(is_live(s) for s in sources):
        viz = visualiser(rerun, rerun_file, rerun_url, out, rerun_port)
        with stoppable():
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
                truth_of(truth),
            )
        return
    records, report = read_records(sources[0], strict=strict, limits=cfg.limits, origin=lla)
    records = surveyed(trackable(records, sources[0], "track"), anchors, strict)
    viz = visualiser(rerun, rerun_file, rerun_url, out, rerun_port)
    geo = GeoTracks(report.geo) if wgs84 else None
    with stoppable():
        summary = run_online(records, cfg, report, out, viz, truth_of(truth), geo=geo)
    report_run(summary, out)
    report_frame(report.geo, geo, out)


def smooth(
    ctx: typer.Context,
    logs: Annotated[
        list[Path], typer.Argument(metavar="LOG", help="log file(s) (.jsonl or .jsonl.gz)")
    ],
    out: OutOpt,
    config: ConfigOpt = None,
    strict: StrictOpt = False,
    rerun: RerunOpt = RerunMode.none,
    rerun_file: RerunFileOpt = None,
    rerun_url: RerunUrlOpt = RERUN_URL,
    rerun_port: RerunPortOpt = 9876,
    truth: TruthOpt = None,
    progress: Annotated[bool, typer.Option(help="progress bar")] = True,
    chunk_s: Annotated[
        float | None, typer.Option("--chunk-s", help="smooth in chunks this long, s")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="processes for the chunks")] = None,
    engine: Annotated[
        Literal["local", "ray"],
        typer.Option(help="several logs: local (one after the other) or ray"),
    ] = "local",
    address: Annotated[
        str | None, typer.Option(help="ray: an existing cluster (default: a local Ray)")
    ] = None,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout-s", min=0.1, help="ray: give up connecting after, s")
    ] = 30.0,
    anchors: AnchorsOpt = None,
    origin: OriginOpt = None,
    wgs84: Wgs84Opt = False,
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
    from fgloc.io.geo import GeoTracks, parse_origin
    from fgloc.pipeline.loop import read_records, run_batch

    declare_inputs(ctx, *logs, config, truth, anchors)
    chunking = {"chunk_s": chunk_s, "workers": workers}
    cfg = load_config(config, batch={k: v for k, v in chunking.items() if v is not None})
    chunks_on_ray = len(logs) == 1 and engine == "ray" and cfg.batch.chunk_s > 0
    if (anchors is not None or origin is not None or wgs84) and (len(logs) > 1 or engine == "ray"):
        raise ConfigError("--anchors, --origin and --wgs84 take one log, smoothed locally")
    lla = parse_origin(origin) if origin is not None else None
    if not chunks_on_ray and (len(logs) > 1 or engine == "ray"):
        _smooth_many(
            logs,
            out,
            cfg,
            engine,
            (address, connect_timeout),
            strict,
            progress,
        )
        return
    records, report = read_records(str(logs[0]), strict=strict, limits=cfg.limits, origin=lla)
    records = surveyed(trackable(records, str(logs[0]), "smooth"), anchors, strict)
    viz = visualiser(rerun, rerun_file, rerun_url, out, rerun_port)
    geo = GeoTracks(report.geo) if wgs84 else None
    with stoppable(), _chunk_map(chunks_on_ray, address, connect_timeout) as chunk_map:
        summary = run_batch(
            records,
            cfg,
            report,
            out,
            viz,
            truth_of(truth),
            progress=progress,
            chunk_map=chunk_map,
            geo=geo,
        )
    report_run(summary, out)
    report_frame(report.geo, geo, out)


PEEK_RECORDS = 100_000  # read ahead for a measurement the tracker uses, at most
SNAPSHOT_AT_S = 60.0  # the demo's suggested picture (README's), or half a shorter run

OriginOpt = Annotated[
    str | None,
    typer.Option(
        "--origin", help="LAT,LON,H (WGS84): the local ENU frame's origin for geo records"
    ),
]
Wgs84Opt = Annotated[
    bool,
    typer.Option("--wgs84", help="every estimate in WGS84 too (lla), and DIR/tracks.geojson"),
]
AnchorsOpt = Annotated[
    Path | None,
    typer.Option(
        "--anchors",
        help="anchor records (`fgloc survey --out`) in place of the log's of the same ids",
    ),
]


def report_frame(frame: GeoFrame, geo: GeoTracks | None, out: Path) -> None:
    """Where the log's geo records were placed, and the WGS84 tracks, if any."""
    if frame.origin is not None:
        lat, lon, h = frame.origin
        typer.echo(
            f"ENU origin {lat:.7f}, {lon:.7f}, {h:.2f} m (from {frame.source}); "
            f"{frame.converted} geo records placed in it"
        )
    for text in frame.warnings:
        typer.echo(f"warning: {text}")
    if geo is None:
        return
    if frame.origin is None:
        typer.echo("--wgs84: no origin (no --origin, no geo record): no WGS84 written")
        return
    typer.echo(f"WGS84 tracks of {len(geo.tracks)} nodes -> {out / 'tracks.geojson'}")


def surveyed(
    records: Iterator[Record], anchors: Path | None, strict: bool = False
) -> Iterator[Record]:
    """`records` with the anchor records of `anchors` in place of the log's (as they are
    without a file); the file's bad lines are skipped and said (`strict`: an error)."""
    if anchors is None:
        return records
    from fgloc.pipeline.survey import bad_lines_said, read_anchors, with_anchors

    found, report = read_anchors(anchors, strict=strict)
    if report.bad:
        typer.echo(f"{anchors}{bad_lines_said(report)}")
    return with_anchors(records, found, lambda text: typer.echo(f"{anchors}: {text}"))


def trackable(records: Iterator[Record], source: str, command: str) -> Iterator[Record]:
    """`records` as they are, unless the log is a Locate3D peer network (peer records and
    none of the measurements `track` and `smooth` use): then a LogFormatError that names the
    command that can (`fgloc network`), before any output is written (not "0 estimates")."""
    from fgloc.core.records import CameraTrack, Fix, Odometry, Peer, Range, Tdoa, TwrOverheard

    head: list[Record] = []
    peers = usable = False
    for record in records:
        head.append(record)
        if isinstance(record, Range | Tdoa | TwrOverheard | Odometry | Fix | CameraTrack):
            usable = True
            break
        peers = peers or isinstance(record, Peer)
        if len(head) >= PEEK_RECORDS:  # that many records and not one measurement it uses
            break
    if peers and not usable:
        raise LogFormatError(
            source,
            0,
            f"a peer network (Locate3D: peer records, no ranges, TDoAs or odometry), "
            f"which `fgloc {command}` cannot use: locate it with `fgloc network {source} "
            f"--out DIR`",
        )
    return itertools.chain(head, records)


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
    with stoppable():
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
        bad_format = strict and any(st.exit_code == LogFormatError.exit_code for st in failed)
        raise typer.Exit(2 if bad_format else 1)


def eval_cmd(
    estimates: Annotated[Path, typer.Argument(metavar="ESTIMATES", help="estimates.jsonl")],
    truth: Annotated[Path, typer.Argument(metavar="TRUTH", help="truth.jsonl")],
    align: Annotated[AlignMode, typer.Option(help=ALIGN_HELP)] = AlignMode.none,
    log: Annotated[
        Path | None,
        typer.Option(help="the log the estimates came from: its anchors are left out too"),
    ] = None,
    config: CheckedConfigOpt = None,
) -> None:
    """Median, p75 and p90 error (horizontal and 3-D) and coverage per class of node.

    Anchors (the anchor records in TRUTH, and in --log) are not estimated: they are left out
    of the table and of coverage, and counted. With --align, each frame's fitted transform
    (or why it could not be fitted) comes first."""
    check_config(config)
    from fgloc.core.records import Anchor, Estimate, Truth
    from fgloc.eval.align import align_estimates, format_fits
    from fgloc.eval.metrics import evaluate, format_table
    from fgloc.io.logformat import read_log

    est_records, est_report = read_log(estimates)
    truth_records, _ = read_log(truth)
    ests = [r for r in est_records if isinstance(r, Estimate)]
    truths = [r for r in truth_records if isinstance(r, Truth)]
    anchors = {r.id for r in truth_records if isinstance(r, Anchor)}
    if log is not None:
        anchors |= {r.id for r in read_log(log)[0] if isinstance(r, Anchor)}
    span = (min(r.t for r in truths), max(r.t for r in truths)) if truths else None
    if est_report.bad:
        typer.echo(est_report.summary())
    if align != AlignMode.none:
        ests, fits = align_estimates(ests, truths, align)
        typer.echo(format_fits(fits, align))
    typer.echo(format_table(evaluate(ests, truths, span, anchors=anchors)))


def demo(
    out: OutOpt = Path("fgloc-demo"),
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 120.0,
    rerun: RerunOpt = RerunMode.save,
    config: ConfigOpt = None,
) -> None:
    """Simulate the TrackIO testbed, track it online and score it, in one go: the main job on
    the built-in default, with the accuracy table and a Rerun recording (DIR/recording.rrd)."""
    from fgloc.core.config import load_config
    from fgloc.eval.metrics import evaluate, format_table
    from fgloc.io.logformat import ReadReport
    from fgloc.pipeline.loop import run_online
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio, write_simulation

    sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration))
    log_path, _ = write_simulation(sim, out)
    viz = visualiser(rerun, out / "recording.rrd", RERUN_URL, out)
    report = ReadReport(str(log_path), lines=len(sim.records), records=len(sim.records))
    summary = run_online(
        sim.records, load_config(config), report, out, viz, sim.truth, keep_estimates=True
    )
    report_run(summary, out)
    span = (sim.scenario.t0_s, sim.scenario.t0_s + duration)
    typer.echo(format_table(evaluate(summary.estimates, sim.truth, span)))
    if rerun == RerunMode.save:
        rrd = out / "recording.rrd"
        typer.echo(f"Rerun recording -> {rrd} (open with: rerun {rrd})")
        at_s = span[0] + min(SNAPSHOT_AT_S, duration / 2.0)  # inside the recording's time
        typer.echo(f"a picture of it: fgloc snapshot {rrd} --at-s {at_s:g} --out {out}")
