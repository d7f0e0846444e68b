"""The live commands: `fgloc track SOURCE... --protocol P` on devices (called by `track`),
`fgloc replay CAPTURE...`, `fgloc emulate SCENARIO`, `fgloc bench serial-fuzz`."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated, Any

import typer

from fgloc.cli.common import CheckedConfigOpt, OutOpt, check_config, report_run
from fgloc.cli.types import (
    IntList,
    ProtocolOpt,
    duration_option,
    names_option,
    positive_option,
    protocol_choices,
    seeds_of,
    seeds_option,
)
from fgloc.core.errors import ConfigError

MAX_SPEED = 1_000.0  # emulated real time x this at most


def is_live(spec: str) -> bool:
    """A source that is a device or a URL rather than a log file. A named pipe and `-`
    (standard input) are read as logs; so is a directory, which is then an error that says
    so (it is not a device)."""
    if "://" in spec:
        return True
    path = Path(spec.split("?")[0])
    if spec.startswith("/dev/"):
        return True
    try:
        return path.exists() and not (path.is_file() or path.is_dir() or path.is_fifo())
    except OSError:
        return False


def track_sources(
    specs: list[str],
    out: Path,
    protocol: str,
    mapping: Path | None,
    baud: int,
    duration: float | None,
    until_idle: float | None,
    cfg: Any,
    viz: Any,
    truth: Any,
) -> None:
    """`fgloc track` on live sources: run, then print the run and link summary. Several log
    files (no device among them) are merged by record time instead."""
    from fgloc.io.live.mapping import load_mapping
    from fgloc.pipeline.live import LiveOptions, track_live

    files = [s for s in specs if not is_live(s)]
    if files and len(files) < len(specs):
        raise ConfigError(
            "give log files or devices, not both: replay a device's capture "
            "with `fgloc replay` to combine it with a log"
        )
    if files:
        from fgloc.pipeline.loop import run_online
        from fgloc.pipeline.merge import merge_logs

        records, report = merge_logs(files, cfg.limits)
        report_run(run_online(records, cfg, report, out, viz, truth), out)
        return

    opts = LiveOptions(protocol, duration, until_idle, baud=baud)
    result = track_live(specs, cfg, out, load_mapping(mapping), opts, viz, truth)
    _report_live(result, out)


def _report_live(result: Any, out: Path) -> None:
    report_run(result.summary, out)
    live = result.live
    for src in live["sources"]:
        p = src["parser"]
        typer.echo(
            f"  {src['source']} ({src['protocol']}): {src['rx_bytes']} bytes, "
            f"{p.get('frames', 0)} frames, {p.get('bad_frames', 0)} bad, "
            f"{p.get('garbage_bytes', 0)} garbage bytes, {p.get('partial', 0)} partial, "
            f"{src['reconnects']} reconnects, gaps {src['gap_s_total']} s"
        )
    for problem in live["problems"]:
        typer.echo(f"  problem: {problem}")
    lat = result.latency_ms
    if lat.get("rounds"):
        typer.echo(
            f"byte-to-estimate latency over {lat['rounds']} rounds: p50 {lat['p50']} ms, "
            f"p99 {lat['p99']} ms, max {lat['max']} ms"
        )
    if live.get("resume_s"):
        typer.echo(
            "tracking resumed "
            + ", ".join(f"{s:.2f} s" for s in live["resume_s"])
            + " after the link came back"
        )


def bench_live_cmd(
    protocols: Annotated[
        str, names_option(protocol_choices, "a comma list of protocols, or all")
    ] = "jsonl",
    duration: Annotated[float, duration_option("seconds of scenario per run")] = 30.0,
    unplug: Annotated[bool, typer.Option(help="also a run with a 1 s unplug")] = True,
    config: CheckedConfigOpt = None,
) -> None:
    """Byte-to-estimate latency through a real pty at 6 Hz, replay identity, and the time
    tracking takes to resume after the device is unplugged and plugged back."""
    check_config(config)
    from fgloc.bench.live import format_live, live_bench

    names = list(protocol_choices()) if protocols == "all" else protocols.split(",")
    rows = [live_bench(p, duration, unplug, typer.echo) for p in names]
    typer.echo(format_live(rows, duration))


def replay_cmd(
    captures: Annotated[
        list[Path], typer.Argument(metavar="CAPTURE", help="capture files, or a run's folder")
    ],
    out: OutOpt,
    config: CheckedConfigOpt = None,
) -> None:
    """Re-parse the captures of a live run and track again: the same estimates, bit for bit
    (the configuration, protocol and mapping come from the captures)."""
    check_config(config)
    from fgloc.pipeline.live import replay

    result = replay(captures, out)
    _report_live(result, out)
    for path in result.live.get("truncated_captures", []):
        typer.echo(f"  {path}: ended mid-frame (a killed run); read to its last complete frame")


def emulate_cmd(
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="trackio (simulated) or a log file")
    ],
    protocol: ProtocolOpt = "jsonl",
    pty: Annotated[bool, typer.Option("--pty", help="serve on pseudo-terminals")] = False,
    tcp: Annotated[
        str | None, typer.Option("--tcp", help="serve on HOST:PORT (one port per device)")
    ] = None,
    info: Annotated[
        Path, typer.Option("--info", help="JSON: the sources to read, mapping, timing")
    ] = Path("emulator.json"),
    link_dir: Annotated[
        Path | None, typer.Option("--link-dir", help="where the ptys' stable links go")
    ] = None,
    duration: Annotated[float, duration_option("trackio: seconds")] = 60.0,
    seed: int = 1,
    speed: Annotated[float, positive_option("real time x this", MAX_SPEED)] = 1.0,
    unplug_at: Annotated[
        float | None, typer.Option("--unplug-at-s", help="take the devices away at this second")
    ] = None,
    unplug_for: Annotated[float, typer.Option("--unplug-for-s", help="for this long, s")] = 1.0,
    unplug_devices: Annotated[
        str | None, typer.Option("--unplug-devices", help="only these devices (default all)")
    ] = None,
    devices: Annotated[
        str | None, typer.Option(help="DWM: only these measuring nodes, comma separated")
    ] = None,
    noise: Annotated[
        float, typer.Option(help="share of frames with garbage before them / cut short")
    ] = 0.0,
    config: CheckedConfigOpt = None,
) -> None:
    """Play a scenario in real time as devices on ptys or TCP ports (loopback); the sources
    to give `fgloc track`, the mapping file and the truth are written beside --info."""
    check_config(config)
    from fgloc.sim.emulator import Emulator, EmulatorOptions

    if pty == (tcp is not None):
        raise ConfigError("give exactly one of --pty and --tcp HOST:PORT")
    records, truth = _scenario(scenario, duration, seed)
    host_port = ("127.0.0.1", 0)
    if tcp is not None:
        host, _, port = tcp.rpartition(":")
        if not port.isdigit() or host not in ("127.0.0.1", "localhost", "::1"):
            raise ConfigError(f"--tcp takes a loopback HOST:PORT, got '{tcp}'")
        host_port = ("127.0.0.1", int(port))
    opts = EmulatorOptions(
        protocol=protocol,
        transport="pty" if pty else "tcp",
        tcp=host_port,
        link_dir=link_dir or info.parent,
        info=info,
        speed=speed,
        unplug_at=unplug_at,
        unplug_for=unplug_for,
        devices=set(devices.split(",")) if devices else None,
        noise=noise,
        seed=seed,
        unplug_devices=set(unplug_devices.split(",")) if unplug_devices else None,
    )
    emulator = Emulator(records, opts)
    with contextlib.ExitStack() as held:  # the folders it writes in, held while it plays
        inputs = [] if scenario == "trackio" else [Path(scenario)]
        _claim_emulator_files(held, emulator, info, truth is not None, inputs)
        if truth is not None:
            from fgloc.io.logformat import write_log

            write_log(info.parent / "truth.jsonl", truth)
        typer.echo(
            f"emulating {len(emulator.scripts)} {protocol} device(s): "
            + ", ".join(tr.spec for tr in emulator.transports)
            + f" (info -> {info})"
        )
        done = emulator.run()
    typer.echo(f"done: {sum(done['sent_bytes'])} bytes sent")


def _claim_emulator_files(
    held: contextlib.ExitStack, emulator: Any, info: Path, truth: bool, inputs: list[Path]
) -> None:
    """List the emulator's files (the info file, mapping.yaml, truth.jsonl beside it; the
    ptys' links and their `.new` in the link folder) in their folders' manifests, each folder
    held while it plays: an earlier emulator's files there are replaced, a user's refused."""
    from glob import escape

    from fgloc.io.names import Product
    from fgloc.io.outputs import output_folder

    beside = [info.name, *(["mapping.yaml"] if emulator.opts.protocol != "jsonl" else [])]
    beside += ["truth.jsonl"] if truth else []
    links = [
        name
        for tr in emulator.transports
        if tr.kind == "pty"
        for name in (Path(tr.spec).name, Path(tr.spec).name + ".new")
    ]
    link_dir = emulator.opts.link_dir
    info.parent.mkdir(parents=True, exist_ok=True)
    if link_dir.resolve() == info.parent.resolve():
        folders = {info.parent: beside + links}
    else:
        folders = {info.parent: beside, link_dir: links}
    for folder, names in folders.items():
        product = Product("emulator", tuple(escape(n) for n in names))
        opened = held.enter_context(output_folder(folder, [product], inputs))
        for name in names:
            opened.add(name, product.group)


def _scenario(name: str, duration: float, seed: int) -> tuple[list[Any], list[Any] | None]:
    """The records to play, and their truth (trackio)."""
    from fgloc.io.logformat import read_log

    if name == "trackio":
        from fgloc.core.records import Truth
        from fgloc.sim.trackio import TrackioScenario, simulate_trackio

        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration))
        return list(sim.records), [t for t in sim.truth if isinstance(t, Truth)]
    records, _ = read_log(name)
    return records, None


def serial_fuzz_cmd(
    inputs: Annotated[int, typer.Option(help="fuzzed inputs per protocol")] = 100_000,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("0"),
    config: CheckedConfigOpt = None,
) -> None:
    """Fuzz every device protocol's frame parser and stream decoder with mutated real frames
    and random bytes; exit 1 on any exception but the protocol's typed FrameError."""
    check_config(config)
    from fgloc.bench.fuzz_protocols import fuzz_protocols

    failed = False
    for seed in seeds:
        report = fuzz_protocols(inputs, seed)
        typer.echo(report.table())
        failed = failed or bool(report.untyped)
    if failed:
        raise typer.Exit(1)
