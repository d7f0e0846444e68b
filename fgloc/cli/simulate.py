"""`fgloc simulate trackio`, `fgloc simulate pnploc` and `fgloc import plaza`: commands that
write a log (and its truth) for the others to read, thin typer layers over `fgloc.sim` and
`fgloc.io.plaza`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer
from pydantic import ValidationError

from fgloc.cli.common import CheckedConfigOpt, OutOpt, check_config
from fgloc.cli.types import RadioOpt, duration_option, names_option, scenario_from, space_choices
from fgloc.core.errors import ConfigError


def simulate_trackio_cmd(
    out: OutOpt,
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 120.0,
    uav_path: Annotated[Literal["wavy", "straight"], typer.Option(help="the UAV's path")] = "wavy",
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
        Literal["protocol", "fixed"],
        typer.Option(help="protocol (TrackIO's concurrent rounds) or fixed (6 Hz)"),
    ] = "protocol",
    radio: RadioOpt = "typical",
    t0: Annotated[float, typer.Option("--t0-s", help="the log clock's start, s (any epoch)")] = 0.0,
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
    config: CheckedConfigOpt = None,
) -> None:
    """The TrackIO testbed: DIR/log.jsonl, DIR/truth.jsonl, DIR/scenario.json and
    DIR/labels.jsonl (which ranges were NLOS or outliers; never in the log)."""
    check_config(config)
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


def simulate_pnploc_cmd(
    out: OutOpt,
    space: Annotated[
        str, names_option(space_choices, "atrium, building-l, building-k or office", many=False)
    ] = "building-k",
    seed: int = 1,
    duration: Annotated[float, duration_option("seconds")] = 60.0,
    walking: Annotated[int, typer.Option(help="walking tags", min=0)] = 1,
    static: Annotated[int, typer.Option(help="static tags", min=0)] = 2,
    radio: RadioOpt = "typical",
    clock_ppm: Annotated[float, typer.Option(help="largest clock drift of a device")] = 20.0,
    slot_s: Annotated[
        float | None,
        typer.Option("--slot-s", help="TDMA slot of the anchors' schedule, s [the space's, 2 ms]"),
    ] = None,
    noise: Annotated[
        str | None,
        typer.Option(help="a TDoA noise family FAMILY[@STRENGTH] instead of the profile's"),
    ] = None,
    t0: Annotated[float, typer.Option("--t0-s", help="the log clock's start, s (any epoch)")] = 0.0,
    config: CheckedConfigOpt = None,
) -> None:
    """A PnPLoc deployment: DIR/log.jsonl (overheard TWR intervals), DIR/tdoa.jsonl (the
    TDoAs a tag computes from them), DIR/truth.jsonl, DIR/scenario.json, DIR/schedule.json."""
    check_config(config)
    from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc, write_pnploc
    from fgloc.sim.pnploc_noise import parse_noise
    from fgloc.world.radio import radio_profile
    from fgloc.world.spaces import space_named

    radio_profile(radio)
    space_named(space)
    parse_noise(noise)  # an unknown family is a ConfigError naming them
    values: dict[str, object] = dict(
        seed=seed,
        space=space,
        duration_s=duration,
        n_walking=walking,
        n_static=static,
        radio=radio,
        clock_ppm=clock_ppm,
        t0_s=t0,
        noise=noise,
    )
    if slot_s is not None:
        values["slot_s"] = slot_s
    sc = scenario_from(PnplocScenario, values, "simulate pnploc")
    sim = simulate_pnploc(sc)
    log_path, tdoa_path, truth_path = write_pnploc(sim, out)
    typer.echo(
        f"{len(sim.overheard)} records -> {log_path}; {len(sim.tdoa)} -> {tdoa_path}; "
        f"truth -> {truth_path}; a round of {sim.schedule.round_s * 1e3:.0f} ms "
        f"({sim.schedule.update_hz:.1f} Hz)"
    )


def import_plaza_cmd(
    name: Annotated[str, typer.Argument(metavar="NAME", help="plaza1 or plaza2")],
    out: OutOpt,
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="folder of Plaza*_DR/_TD/.mat (gtsam's)")
    ] = None,
    config: CheckedConfigOpt = None,
) -> None:
    """The Plaza range-only datasets shipped in gtsam's Data folder: DIR/log.jsonl.gz (anchors,
    ranges, odometry) and DIR/truth.jsonl.gz (for scoring only)."""
    check_config(config)
    from fgloc.io.plaza import import_plaza

    typer.echo(import_plaza(name, out, data_dir).summary())


def import_lias_cmd(
    run: Annotated[str, typer.Argument(metavar="RUN", help="fast, mid or slow")],
    data_dir: Annotated[
        Path, typer.Option("--data-dir", help="folder of the LIAS UWB_/motion_capture_ CSVs")
    ],
    out: OutOpt,
    config: CheckedConfigOpt = None,
) -> None:
    """The LIAS planar rigid-body recordings (three tags on a trolley, eight anchors):
    DIR/log.jsonl.gz (anchors, the body's tags, ranges) and DIR/truth.jsonl.gz (for scoring
    only)."""
    check_config(config)
    from fgloc.io.lias import import_lias

    typer.echo(import_lias(run, data_dir, out).summary())
