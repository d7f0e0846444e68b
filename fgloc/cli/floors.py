"""`fgloc simulate sweep`, `fgloc floors` and `fgloc bench floors`: floor finding (TrackIO
§3.5), a thin typer layer over `fgloc.sim.sweep`, `fgloc.systems.trackio.floors` and
`fgloc.bench.floors`; `fgloc.cli.main` puts them on the app."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, OutOpt, check_config
from fgloc.cli.types import (
    IntList,
    RadioOpt,
    RadiosOpt,
    duration_option,
    scenario_from,
    seeds_of,
    seeds_option,
)
from fgloc.core.errors import ConfigError, OutputError

FLOORS_NAME = "floors.json"
HEIGHTS_NAME = "heights.jsonl"


def simulate_sweep_cmd(
    out: OutOpt,
    seed: int = 1,
    floors: Annotated[int, typer.Option(help="floors with nodes (nine each)", min=1)] = 3,
    sweep_floors: Annotated[
        int | None, typer.Option(help="floors the sweep reaches, from the lowest (default all)")
    ] = None,
    duration: Annotated[float, duration_option("seconds")] = 60.0,
    climb: Annotated[float, typer.Option(help="the UAV's climb in the sweep, m/s")] = 0.5,
    radio: RadioOpt = "typical",
    t0: Annotated[float, typer.Option("--t0-s", help="the log clock's start, s (any epoch)")] = 0.0,
    config: CheckedConfigOpt = None,
) -> None:
    """A multi-floor building and the UAV's vertical sweep, then tracking: DIR/log.jsonl (no
    altitude records), DIR/truth.jsonl, DIR/scenario.json, DIR/building.json (the floors'
    slab heights that `fgloc floors` reads, and each node's true floor)."""
    check_config(config)
    from fgloc.sim.sweep import SweepScenario, simulate_sweep, write_sweep
    from fgloc.world.radio import radio_profile

    radio_profile(radio)
    sc = scenario_from(
        SweepScenario,
        dict(
            seed=seed,
            floors=floors,
            sweep_floors=sweep_floors,
            duration_s=duration,
            climb_mps=climb,
            radio=radio,
            t0_s=t0,
        ),
        "simulate sweep",
    )
    sim = simulate_sweep(sc)
    log_path, truth_path, building_path = write_sweep(sim, out)
    typer.echo(
        f"{len(sim.records)} records -> {log_path}; truth -> {truth_path}; floors -> "
        f"{building_path}; the sweep ends at t = {sc.t0_s + sim.sweep_end_s:.1f} s"
    )


def floors_cmd(
    ctx: typer.Context,
    log: Annotated[
        Path, typer.Argument(metavar="LOG", help="log file (.jsonl, .jsonl.gz) with a sweep")
    ],
    building: Annotated[Path, typer.Option(help="JSON with the floors' slab heights")],
    out: OutOpt,
    track: Annotated[bool, typer.Option(help="then track the log online with the heights")] = True,
    sweep: Annotated[
        str | None, typer.Option(help="the sweep's START,END times (default: the UAV's hover)")
    ] = None,
    min_prob: Annotated[float, typer.Option(help="declare a floor at this probability")] = 0.95,
    config: Annotated[Path | None, typer.Option("--config", help="YAML overrides")] = None,
) -> None:
    """Every node's floor from the UAV's vertical sweep (TrackIO §3.5): DIR/floors.json (each
    node's floor, its probability and height, or why undetermined), DIR/heights.jsonl (the
    found heights as `altitude` records from the sweep's end); with --track, the online
    tracking of the log with them into DIR (as `fgloc track`), then the floors of nodes out
    of the UAV's reach through the found ones; each estimate carries its node's `floor` and
    `floor_prob` as finally found, and status.json a `floors` section. DIR is held, and
    fgloc's own earlier outputs of these kinds there replaced, as by `fgloc track`."""
    from fgloc.core.config import load_config
    from fgloc.io.folder import OutputFolder, declare_inputs
    from fgloc.io.logformat import read_log, record_line
    from fgloc.io.names import ESTIMATES, FLOORS
    from fgloc.io.outputs import json_document, write_text_atomic
    from fgloc.systems.trackio.floors import Building, FloorFinder, heights_from

    declare_inputs(log, building, config)
    ctx.call_on_close(declare_inputs)
    cfg = load_config(config)
    window = _window(sweep)
    folder = OutputFolder(out)  # held to the end (refusing first): the tracking shares it
    folder.open([FLOORS, ESTIMATES] if track else [FLOORS])
    try:
        finder = FloorFinder(Building.from_json(building), cfg, min_prob)
        records, report = read_log(log)
        floors = finder.find(records, window)
        t_end = max((getattr(r, "t", floors.sweep_t[1]) for r in records), default=0.0)
        heights = heights_from(floors, floors.sweep_t[1], t_end, cfg)
        for name in FLOORS.names:
            folder.add(name, FLOORS.group)
        write_text_atomic(out / HEIGHTS_NAME, "".join(record_line(h) for h in heights))
        if track:
            floors = _track_with_floors(records, report, heights, floors, cfg, out, min_prob)
        _echo_floors(floors.document())
        write_text_atomic(out / FLOORS_NAME, json_document(floors.document()))
    finally:
        folder.close()
    typer.echo(f"floors -> {out / FLOORS_NAME}; {len(heights)} heights -> {out / HEIGHTS_NAME}")


def _window(spec: str | None) -> tuple[float, float] | None:
    if spec is None:
        return None
    try:
        start, end = (float(s) for s in spec.split(","))
    except ValueError as exc:
        raise ConfigError(f"--sweep must be START,END in seconds, not {spec!r}") from exc
    if not end > start:
        raise ConfigError(f"--sweep must end after it starts, not {spec!r}")
    return start, end


def _echo_floors(doc: dict) -> None:
    typer.echo(
        f"sweep {doc['sweep_t'][0]:.1f}-{doc['sweep_t'][1]:.1f} s, UAV at "
        f"{doc['uav_z_span_m'][0]:.1f}-{doc['uav_z_span_m'][1]:.1f} m: {doc['found']} floors "
        f"found, {doc['undetermined']} undetermined"
    )
    for node_id, node in doc["nodes"].items():
        if node["floor"] is not None:
            typer.echo(
                f"  {node_id}: floor {node['floor']} (P {node['prob']:.3f}), z "
                f"{node['z_m']:.2f} +- {node['sigma_z_m']:.2f} m"
            )
        else:
            typer.echo(f"  {node_id}: floor undetermined: {node['reason']}")


def _track_with_floors(records, report, heights, floors, cfg, out: Path, min_prob: float):  # type: ignore[no-untyped-def]
    """Track with the heights, then find the floors of nodes out of the sweep's reach
    through the found ones; the estimates get their node's floor as finally found (the
    run's own estimates.jsonl and status.json, each replaced atomically)."""
    from fgloc.core.records import Estimate
    from fgloc.io.logformat import read_log, record_line
    from fgloc.io.outputs import json_document, write_text_atomic
    from fgloc.pipeline.loop import run_online
    from fgloc.systems.trackio.floors import with_floor, with_heights
    from fgloc.systems.trackio.multihop import multihop_floors

    summary = run_online(with_heights(records, heights), cfg, report, out)
    estimates_path, status_path = out / "estimates.jsonl", out / "status.json"
    estimates = [e for e in read_log(estimates_path)[0] if isinstance(e, Estimate)]
    floors = multihop_floors(floors, records, estimates, cfg, min_prob)
    lines = [record_line(with_floor(e, floors)) for e in estimates]
    write_text_atomic(estimates_path, "".join(lines))
    try:
        status = json.loads(status_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise OutputError(f"cannot read back {status_path}: {exc}") from exc
    status["floors"] = floors.document()
    write_text_atomic(status_path, json_document(status))
    typer.echo(f"{summary.rounds} rounds, {summary.n_estimates} estimates -> {estimates_path}")
    return floors


def bench_floors_cmd(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    radio: RadiosOpt = "all",
    track_s: Annotated[float, typer.Option("--track-s", help="tracking after the sweep, s")] = 30.0,
    floors: Annotated[int, typer.Option(help="floors with nodes", min=2)] = 3,
    reference: Annotated[bool, typer.Option(help="also track with the true heights")] = False,
    config: CheckedConfigOpt = None,
) -> None:
    """Floor finding per radio profile: floors correct, wrong, undetermined after one sweep,
    height error, then the online tracking error with the found heights and without; and a
    sweep short of the top floor."""
    check_config(config)
    from fgloc.bench.floors import floors_bench, format_floors, format_missed, missed_floor_bench
    from fgloc.world.radio import radio_names

    seed_list = list(seeds)
    radios = radio_names(radio)
    rows = floors_bench(seed_list, radios, track_s, floors, reference)
    typer.echo(format_floors(rows, seed_list, track_s))
    typer.echo("")
    typer.echo(format_missed(missed_floor_bench(seed_list, "typical", floors), "typical"))
