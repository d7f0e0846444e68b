"""`fgloc bench virtual` and `fgloc simulate camera`: virtual anchors (Locate3D §3.2), a thin
typer layer over `fgloc.bench.virtual` and `fgloc.sim.camera`. `fgloc.cli.main` puts
them on the app."""

from __future__ import annotations

from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, OutOpt, check_config
from fgloc.cli.types import IntList, duration_option, seeds_of, seeds_option
from fgloc.core.errors import ConfigError

MAX_PEOPLE = 1_000  # in one camera simulation
MAX_CURVE = 20  # points of the virtual-anchor curve
MAX_VIRTUAL = 996  # the medium network's nodes that are not anchors
VIEWS = {
    1: ((0.0, 0.0, 20.0, 15.0),),
    2: ((0.0, 0.0, 12.0, 15.0), (8.0, 0.0, 20.0, 15.0)),  # overlapping by 4 m
}
SeedsOpt = Annotated[IntList, seeds_option("first-last (parameters were chosen on 1-3)")]
CamerasOpt = Annotated[int, typer.Option(help="1: one camera on 20 m x 15 m; 2: two halves")]
PeopleOpt = Annotated[
    int, typer.Option(help="people walking, companions included", min=1, max=MAX_PEOPLE)
]
NodesOpt = Annotated[
    int, typer.Option("--nodes", help="people who carry a node", min=0, max=MAX_PEOPLE)
]
PairsOpt = Annotated[
    int, typer.Option(help="node carriers with a node-less companion", min=0, max=MAX_PEOPLE)
]
DurationOpt = Annotated[float, duration_option("seconds per seed")]


def _views(cameras: int) -> tuple[tuple[float, float, float, float], ...]:
    if cameras not in VIEWS:
        raise ConfigError(f"--cameras must be 1 or 2, not {cameras}")
    return VIEWS[cameras]


def bench_virtual(
    seeds: SeedsOpt = seeds_of("4-8"),
    duration: DurationOpt = 180.0,
    window: Annotated[
        float, typer.Option("--window-s", help="registration window, s (the paper's 45)")
    ] = 45.0,
    cameras: CamerasOpt = 1,
    people: PeopleOpt = 12,
    nodes: NodesOpt = 6,
    pairs: PairsOpt = 1,
    curve: Annotated[
        str,
        typer.Option(
            help="virtual anchors over the medium network (Fig. 18b): counts, or '' for none"
        ),
    ] = "0,10,25,50,100",
    curve_seeds: Annotated[IntList, seeds_option("the medium network's seeds")] = seeds_of("1-2"),
    config: CheckedConfigOpt = None,
) -> None:
    """Virtual-anchor registration per noise case and seed: registered, correct and FALSE
    registrations, the share registered per window, and the error of the fixes; then the
    medium network's error against the number of virtual anchors in the solve."""
    check_config(config)
    from fgloc.bench.virtual import TUNED_ON, format_virtual, virtual_bench
    from fgloc.sim.camera import CameraScenario

    counts: list[int] = []
    if curve.strip():
        try:
            counts = [int(k) for k in curve.split(",")]
        except ValueError as err:
            raise ConfigError(f"--curve {curve!r}: counts separated by commas") from err
        if len(counts) > MAX_CURVE or not all(0 <= k <= MAX_VIRTUAL for k in counts):
            raise ConfigError(
                f"--curve {curve!r}: at most {MAX_CURVE} counts, each 0 to {MAX_VIRTUAL}"
            )
    sc = CameraScenario(
        duration_s=duration,
        people=people,
        with_node=nodes,
        lockstep_pairs=pairs,
        views=_views(cameras),
    )
    typer.echo(
        f"Virtual anchors: seeds {seeds} (parameters chosen on seeds {TUNED_ON}), "
        f"{people} people, {nodes} with nodes, {pairs} lockstep pair(s), {cameras} camera(s), "
        f"{duration:.0f} s, {window:.0f} s windows"
    )
    typer.echo(format_virtual(virtual_bench(list(seeds), scenario=sc, window_s=window), window))
    if counts:
        from fgloc.bench.virtual_curve import format_curve, virtual_curve

        typer.echo(format_curve(virtual_curve(list(curve_seeds), counts)))


def simulate_camera_cmd(
    out: OutOpt,
    seed: int = 1,
    duration: DurationOpt = 120.0,
    cameras: CamerasOpt = 1,
    people: PeopleOpt = 12,
    nodes: NodesOpt = 6,
    pairs: PairsOpt = 1,
    node_sigma: Annotated[float, typer.Option(help="node trajectory error, m")] = 0.3,
    camera_sigma: Annotated[float, typer.Option(help="camera error, m")] = 0.08,
    local_frame: Annotated[bool, typer.Option(help="nodes in a random local frame")] = False,
    config: CheckedConfigOpt = None,
) -> None:
    """Write people walking past cameras: log.jsonl (camera_track records), nodes.jsonl (the
    node trajectories as estimate records) and truth.jsonl."""
    check_config(config)
    from fgloc.sim.camera import CameraScenario, simulate_camera, write_camera_sim

    sc = CameraScenario(
        seed=seed,
        duration_s=duration,
        people=people,
        with_node=nodes,
        lockstep_pairs=pairs,
        views=_views(cameras),
        node_sigma_m=node_sigma,
        camera_sigma_m=camera_sigma,
        local_frame=local_frame,
    )
    sim = simulate_camera(sc)
    paths = write_camera_sim(sim, out)
    typer.echo(
        f"wrote {len(sim.tracks)} camera_track records on {len(sim.person_of)} tracks, "
        f"{len(sim.nodes)} node trajectories: {', '.join(str(p) for p in paths)}"
    )
