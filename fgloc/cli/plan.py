"""`fgloc plan`: planning commands, a thin typer layer over `fgloc.systems.pnploc.plan` and
`fgloc.systems.pnploc.plan_map`. `fgloc.cli.main` mounts `plan_app` as `plan`; errors are
fgloc's typed errors, which `fgloc.cli.main.main` turns into one line and an exit code.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, check_config, out_file
from fgloc.core.errors import ConfigError
from fgloc.systems.pnploc.thresholds import CANDIDATE_Z_M, Thresholds
from fgloc.viz.base import RerunMode

if TYPE_CHECKING:
    from fgloc.systems.pnploc.plan import Advice
    from fgloc.systems.pnploc.plan_map import MapSummary, PlanMap
    from fgloc.world.spaces import Point3, Space

plan_app = typer.Typer(
    no_args_is_help=True, help="Planning: where to put the next anchor (PnPLoc §II-D)."
)
DEFAULT = Thresholds()
HEATMAP_NAME = "heatmap.png"  # `plan anchors --out DIR`
EDGES_NAME = "plan.jsonl"  # `plan edges`: the measure records, as `simulate locate3d` names them
NEXT_ANCHOR = "next"  # the name of the anchor --what-if adds at the spot
COLOUR_KEY = (
    "expected error from 0.01 m dark blue to 1 m yellow on a log scale; green: feasible for "
    "the next anchor; washed out: not feasible; grey: no fix"
)


@plan_app.command(
    "anchors", short_help="Is this a good place for the next anchor, and the floor's error map"
)
def anchors_cmd(
    space: Annotated[
        str | None, typer.Option(help="built-in floor plan: atrium, building-l or building-k")
    ] = None,
    plan: Annotated[
        Path | None, typer.Option("--plan", help="floor plan JSON (outline, walls, anchors)")
    ] = None,
    anchors: Annotated[
        Path | None,
        typer.Option("--anchors", help="log whose anchor records are deployed (default: plan's)"),
    ] = None,
    at: Annotated[str | None, typer.Option("--at", help="candidate spot X,Y[,Z] in metres")] = None,
    measured: Annotated[
        Path | None,
        typer.Option("--measured", help="log of range records (rx_dbm) from the technician"),
    ] = None,
    tech: Annotated[
        str | None, typer.Option("--tech", help="the technician node's ID in --measured")
    ] = None,
    t1: Annotated[float, typer.Option("--t1", help="T1: metres off the bisector, at most")] = (
        DEFAULT.t1_m
    ),
    t2: Annotated[float, typer.Option("--t2", help="T2: metres to any anchor, at least")] = (
        DEFAULT.t2_m
    ),
    t3: Annotated[
        float, typer.Option("--t3", help="T3: dBm from the third-strongest anchor, at least")
    ] = DEFAULT.t3_dbm,
    cell_m: Annotated[float, typer.Option("--cell-m", help="map cell size, m")] = 0.5,
    sigma_m: Annotated[float, typer.Option("--sigma-m", help="TDoA sigma for the error map")] = (
        0.1
    ),
    z: Annotated[
        float, typer.Option("--z", help="the next anchor's height (where --at has none), m")
    ] = CANDIDATE_Z_M,
    png: Annotated[
        Path | None, typer.Option("--out", help=f"output folder: the heat map, DIR/{HEATMAP_NAME}")
    ] = None,
    rerun: Annotated[
        RerunMode, typer.Option("--rerun", help="show the maps in Rerun")
    ] = RerunMode.none,
    rerun_file: Annotated[
        Path | None, typer.Option("--rerun-file", help="recording for --rerun save")
    ] = None,
    rerun_url: Annotated[str, typer.Option("--rerun-url", help="viewer for --rerun connect")] = (
        "rerun+http://127.0.0.1:9876/proxy"
    ),
    rerun_port: Annotated[int, typer.Option("--rerun-port", help="port for --rerun serve")] = 9876,
    what_if: Annotated[
        bool, typer.Option("--what-if", help="also the expected error with an anchor at the spot")
    ] = False,
    config: CheckedConfigOpt = None,
) -> None:
    """Is this a good place for the next anchor (T1 off a bisector, T2 spacing, T3 power from
    three anchors), and how far to move; with the floor's feasible region and expected tag
    error (a GDOP heat map) as text, a PNG (--out DIR) and a Rerun view (--rerun)."""
    check_config(config)
    from fgloc.systems.pnploc.floorplan import load_floor_plan
    from fgloc.systems.pnploc.plan_map import plan_map

    if rerun == RerunMode.save and rerun_file is None:
        raise ConfigError("--rerun save needs a file: --rerun-file plan.rrd")
    floor = load_floor_plan(space, plan)
    deployed = _deployed(anchors, floor)
    thresholds = Thresholds(t1, t2, t3)
    the_map = plan_map(floor, deployed, thresholds, cell_m, sigma_m, candidate_z_m=z)
    advice = _advice(at, measured, tech, deployed, thresholds, floor, the_map, z)
    text = format_plan(floor.name, len(deployed), the_map, advice, sigma_m)
    if what_if and advice is not None and advice.world_p is not None:
        more = {**deployed, NEXT_ANCHOR: advice.world_p}
        after = plan_map(floor, more, thresholds, cell_m, sigma_m, candidate_z_m=z)
        text += "\n" + format_what_if(the_map, after)
    typer.echo(text)
    if png is not None or rerun != RerunMode.none:
        from fgloc.io.folder import declare_inputs

        declare_inputs(plan, anchors, measured)  # no output here may replace them
        try:
            _outputs(
                floor,
                the_map,
                deployed,
                advice,
                text,
                png,
                rerun,
                rerun_file,
                rerun_url,
                rerun_port,
            )
        finally:
            declare_inputs()


def format_advice(advice: Advice) -> str:
    """The advice as lines for the technician."""
    where = "the measured spot" if advice.world_p is None else _xyz(advice.world_p)
    verdict = "a good place" if advice.feasible else "not a good place"
    heard = " ".join(advice.heard) or "none"
    rows = [
        f"candidate {where}: {verdict} for the next anchor",
        f"  T1 off the bisector of {advice.pair[0]}-{advice.pair[1]}: "
        f"{advice.t1.value:.2f} m (at most {advice.t1.limit:.2f} m)  {_verdict(advice.t1.passed)}"
        f"; {advice.apex_m:.1f} m from its equilateral apex",
        f"  T2 nearest anchor {advice.nearest}: {advice.t2.value:.2f} m "
        f"(at least {advice.t2.limit:.2f} m)  {_verdict(advice.t2.passed)}",
        f"  T3 third-strongest power: {advice.t3.value:.1f} dBm (at least {advice.t3.limit:.1f} "
        f"dBm)  {_verdict(advice.t3.passed)}; heard at T3: {heard}",
    ]
    move = advice.move
    if move is not None:
        rows.append(
            f"  move {move.distance_m:.1f} m {move.direction} (dx {move.dx_m:+.2f} m, "
            f"dy {move.dy_m:+.2f} m) to {_xyz(move.world_p_to)}: {move.source}"
        )
    elif advice.no_move:
        rows.append(f"  {advice.no_move}")
    return "\n".join(rows)


def format_error(summary: MapSummary) -> str:
    """The expected error's median, p90 and coverage, in one phrase."""
    if not math.isfinite(summary.median_error_m):
        return "no part of the floor is covered"
    return (
        f"median {summary.median_error_m:.2f} m, p90 {summary.p90_error_m:.2f} m over the "
        f"{100 * summary.covered_share:.0f} % of the floor the TDoAs cover"
    )


def format_what_if(before: PlanMap, after: PlanMap) -> str:
    """The expected error with the new anchor, on the floor covered before and in all."""
    same = after.summary(over=before.covered)
    return (
        f"with an anchor at the spot: median {same.median_error_m:.2f} m, p90 "
        f"{same.p90_error_m:.2f} m on the floor covered before; "
        f"{100 * same.covered_share:.0f} % of the floor covered"
    )


def format_summary(summary: MapSummary, sigma_m: float) -> str:
    """The map's summary as two lines."""
    return (
        f"expected tag error (TDoA σ {sigma_m:.2f} m, height known): {format_error(summary)}\n"
        f"feasible for the next anchor: {summary.feasible_m2:.1f} m² of {summary.floor_m2:.0f} m²"
    )


def format_plan(
    name: str, n_anchors: int, the_map: PlanMap, advice: Advice | None, sigma_m: float
) -> str:
    head = (
        f"{name}: {n_anchors} anchors deployed, {the_map.summary().floor_m2:.0f} m² of floor "
        f"in {the_map.cell_m:g} m cells"
    )
    parts = [head] + ([format_advice(advice)] if advice is not None else [])
    return "\n".join([*parts, format_summary(the_map.summary(), sigma_m)])


def _deployed(anchors: Path | None, floor: Space) -> dict[str, Point3]:
    if anchors is None:
        if not floor.anchors:
            raise ConfigError(f"{floor.name} has no anchors: give --anchors LOG")
        return dict(floor.anchors)
    from fgloc.io.logformat import read_log
    from fgloc.systems.pnploc.plan import deployed_anchors

    return deployed_anchors(read_log(anchors)[0])


def _advice(
    at: str | None,
    measured: Path | None,
    tech: str | None,
    deployed: dict[str, Point3],
    thresholds: Thresholds,
    floor: Space,
    the_map: PlanMap,
    z: float,
) -> Advice | None:
    from fgloc.systems.pnploc.plan import advise_at, advise_measured, measured_at

    if at is not None and measured is not None:
        raise ConfigError("give the candidate by --at X,Y[,Z] or by --measured LOG, not both")
    if at is not None:
        spot = parse_xyz(at, z)
        return advise_at(spot, deployed, thresholds, floor.walls, the_map.nearest_feasible)
    if measured is None:
        if tech is not None:
            raise ConfigError("--tech names the technician node in --measured LOG")
        return None
    if tech is None:
        raise ConfigError("--measured needs --tech ID: the technician node's ID in the log")
    from fgloc.io.logformat import read_log

    ranges, power = measured_at(read_log(measured)[0], tech, deployed)
    return advise_measured(
        ranges, power, deployed, thresholds, floor.walls, the_map.nearest_feasible, z
    )


def parse_xyz(text: str, z_default: float) -> Point3:
    """A spot from `X,Y` or `X,Y,Z` (metres); a `ConfigError` otherwise."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--at takes X,Y or X,Y,Z in metres (got '{text}')")
    return (values[0], values[1], values[2] if len(values) == 3 else z_default)


def _outputs(
    floor: Space,
    the_map: PlanMap,
    deployed: dict[str, Point3],
    advice: Advice | None,
    text: str,
    png: Path | None,
    rerun: RerunMode,
    rerun_file: Path | None,
    rerun_url: str,
    rerun_port: int,
) -> None:
    from fgloc.io.outputs import claim_file
    from fgloc.viz.plan_image import plan_heatmap_rgb
    from fgloc.viz.png import write_png

    spot = advice.world_p if advice is not None else None
    move_to = advice.move.world_p_to if advice is not None and advice.move else None
    rgb = plan_heatmap_rgb(floor, the_map, deployed, spot, move_to)
    if png is not None:
        with out_file(png, HEATMAP_NAME) as heatmap:  # `--out FILE.png` names the file
            write_png(heatmap, rgb)
        typer.echo(f"heat map -> {heatmap} ({COLOUR_KEY})")
    if rerun != RerunMode.none:
        from fgloc.viz.rerun_plan import show_plan
        from fgloc.viz.rerun_viz import RerunTarget

        if rerun == RerunMode.save and rerun_file is not None:
            claim_file(rerun_file)  # fgloc's earlier one replaced; a user's file refused
        path = str(rerun_file) if rerun_file is not None else None
        target = RerunTarget(rerun.value, path, rerun_url, rerun_port)
        show_plan(target, floor, the_map, deployed, rgb, "```\n" + text + "\n```", spot, move_to)
        if rerun == RerunMode.save:
            typer.echo(f"Rerun recording -> {path}")


def _verdict(passed: bool) -> str:
    return "pass" if passed else "FAIL"


def _xyz(p: Point3) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})"


@plan_app.command("edges", short_help="Locate3D's edge selection: which links to measure")
def edges_cmd(
    candidates: Annotated[
        Path, typer.Argument(metavar="CANDIDATES", help="log of candidate records (and anchors)")
    ],
    out: Annotated[Path, typer.Option("--out", help=f"output folder: DIR/{EDGES_NAME}")],
    anchors: Annotated[
        Path | None, typer.Option("--anchors", help="log whose anchor records are deployed")
    ] = None,
    estimates: Annotated[
        Path | None,
        typer.Option("--estimates", help="current estimates: ranges for candidates without one"),
    ] = None,
    measured: Annotated[
        list[Path] | None,
        typer.Option(
            "--measured",
            help="logs of what earlier rounds measured (peer, attitude records): plan the next",
        ),
    ] = None,
    strict: Annotated[bool, typer.Option(help="the first bad line is an error")] = False,
    config: CheckedConfigOpt = None,
) -> None:
    """Locate3D's edge selection (Algorithm 1): the minimum spanning tree of the candidate
    links by their circle of uncertainty, anchors as one vertex; writes `measure` records to
    DIR/plan.jsonl (`--out FILE.jsonl` names the file instead). Candidates that leave
    `angle_ok` out are planned in rounds: first the tree of the longest links; with
    `--measured` (what it gave), the links to add, on the headings the bearings tell."""
    check_config(config)
    import numpy as np

    from fgloc.core.records import Anchor, Candidate, Estimate, Peer
    from fgloc.io.logformat import read_log, write_log
    from fgloc.systems.locate3d.plan import plan_edges
    from fgloc.systems.locate3d.rounds import angles_unknown, first_round, next_round

    records, report = read_log(candidates, strict=strict)
    if anchors is not None:
        records += read_log(anchors, strict=strict)[0]
    earlier = []
    earlier_bad = 0
    for path in measured or []:
        more, part = read_log(path, strict=strict)
        earlier += more
        earlier_bad += part.bad
    world_p = None
    if estimates is not None:
        world_p = {
            e.id: np.asarray(e.xyz)
            for e in read_log(estimates, strict=strict)[0]
            if isinstance(e, Estimate)
        }
    links = [r for r in records if isinstance(r, Candidate)]
    if not links:
        raise ConfigError(f"{candidates}: no candidate records to plan from")
    deployed = {
        r.id: np.asarray(r.xyz, float) for r in [*records, *earlier] if isinstance(r, Anchor)
    }
    unknown = sum(1 for c in links if c.angle_ok is None)
    advice = ""
    no_range = sum(1 for c in links if c.range_est is None)
    if earlier:
        if not any(isinstance(r, Peer) for r in earlier):
            raise ConfigError(
                f"{', '.join(map(str, measured or []))}: no peer records, nothing measured to "
                "plan the next round from"
            )
        second = next_round(links, deployed, earlier)
        plan = second.plan
        advice = (
            "; measure these too, then `fgloc network` on every round's log (one epoch: "
            "`--epoch-s` longer than the rounds took)"
        )
        if not second.anchored:
            advice += (
                "; fewer than four anchors: the coarse layout is in a frame of its own, "
                "and a mirrored one predicts the views poorly"
            )
        if earlier_bad:
            advice += f"; {earlier_bad} bad lines skipped in the measured logs"
    elif angles_unknown(links) and world_p is None:
        plan = first_round(links, sorted(deployed))
        advice = (
            f"; {unknown} candidates say nothing of angles, so this is a first round (the "
            f"longest links' tree): measure it, then `fgloc plan edges {candidates} "
            "--measured LOG` plans the links to add"
        )
    else:
        plan = plan_edges(links, sorted(deployed), world_p)
    inputs = [p for p in (candidates, anchors, estimates, *(measured or [])) if p is not None]
    with out_file(out, EDGES_NAME, inputs) as path:
        write_log(path, plan.measures)
    typer.echo(
        f"{len(plan.measures)} links to measure of {len(links)} candidates -> {path}; "
        f"{plan.components} connected group(s)"
        + (" (the candidates do not connect every node)" if plan.components > 1 else "")
        + advice
        + (f"; {no_range} candidates without range_est left out" if no_range else "")
        + (f"; {report.bad} bad lines skipped" if report.bad else "")
    )
