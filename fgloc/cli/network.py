"""`fgloc network`, `fgloc simulate locate3d` and `fgloc bench locate3d`: peer networks
(Locate3D), a thin typer layer over `fgloc.systems.locate3d`, `fgloc.sim.locate3d` and
`fgloc.bench.locate3d`; `fgloc.cli.main` puts them on the app."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from fgloc.cli.common import CheckedConfigOpt, OutOpt, check_config
from fgloc.cli.types import (
    IntList,
    locate3d_bench_scenarios,
    locate3d_methods,
    locate3d_scenarios,
    names_option,
    peer_profiles,
    seeds_of,
    seeds_option,
)
from fgloc.core.errors import ConfigError
from fgloc.viz.base import RerunMode

if TYPE_CHECKING:
    from fgloc.core.records import Anchor, Record


def network_cmd(
    logs: Annotated[
        list[Path],
        typer.Argument(
            metavar="LOG...", help="log(s) of peer, attitude and anchor records (every round's)"
        ),
    ],
    out: OutOpt,
    epoch_s: Annotated[
        float, typer.Option("--epoch-s", help="a moving network: solve in epochs this long, s")
    ] = 1.0,
    plan: Annotated[
        Path | None, typer.Option("--plan", help="the measure records of the plan (for the view)")
    ] = None,
    strict: Annotated[bool, typer.Option(help="the first bad line is an error")] = False,
    rerun: Annotated[RerunMode, typer.Option(help="show the network in Rerun")] = RerunMode.none,
    rerun_file: Annotated[Path | None, typer.Option(help="--rerun save: the .rrd")] = None,
    config: CheckedConfigOpt = None,
) -> None:
    """Locate and orient a peer network (Locate3D) from no prior layout: DIR/estimates.jsonl
    (each node's position, covariance, orientation where its own angles fix it, and whether
    it is determined, its rigid group and its frame: world, or local:<k> for a component
    without anchors) and DIR/status.json (counts, skipped lines, wall time per stage). Peers
    timed in several epochs are solved epoch by epoch, each from the last."""
    check_config(config)
    import time
    from collections import Counter

    from fgloc.core.records import Measure, Peer
    from fgloc.io.logformat import read_log, write_log
    from fgloc.io.names import ESTIMATES, NETWORK_RECORDING
    from fgloc.io.outputs import claim_file, json_document, output_folder, write_text_atomic
    from fgloc.systems.locate3d.network import solve_epochs

    start = time.perf_counter()
    records: list[Record] = []
    reports = []
    for log in logs:
        more, part = read_log(log, strict=strict)
        records += more
        reports.append(part)
    read_s = time.perf_counter() - start
    if not any(isinstance(r, Peer) for r in records):
        raise ConfigError(f"{', '.join(map(str, logs))}: no peer records to locate a network from")
    own_rrd = rerun == RerunMode.save and rerun_file is None  # a name fgloc chose, in DIR
    products = [ESTIMATES, NETWORK_RECORDING] if own_rrd else [ESTIMATES]
    with output_folder(out, products, [*logs, *([plan] if plan else [])]) as folder:
        for name in ("estimates.jsonl", "status.json"):
            folder.add(name, ESTIMATES.group)
        if own_rrd:
            folder.add(NETWORK_RECORDING.names[0], NETWORK_RECORDING.group)
        registration: Counter[str] = Counter()
        results = solve_epochs(records, epoch_s=epoch_s, counts=registration)
        estimates = [e for r in results for e in r.estimates]
        write_log(out / "estimates.jsonl", estimates)
        seconds: dict[str, float] = {"read": read_s}
        counts: dict[str, int] = dict(registration)
        for r in results:
            for k, v in r.seconds.items():
                seconds[k] = seconds.get(k, 0.0) + v
            for k, n in r.counts.items():
                counts[k] = counts.get(k, 0) + n
        seconds["total"] = time.perf_counter() - start
        status = {
            "epochs": len(results),
            "estimates": len(estimates),
            "determined": sum(1 for e in estimates if e.extra.get("determined")),
            "counts": counts,
            "seconds": {k: round(v, 3) for k, v in seconds.items()},
            "read": {
                "lines": sum(r.lines for r in reports),
                "records": sum(r.records for r in reports),
                "bad": sum(r.bad for r in reports),
            },
            "bad_lines": [
                {
                    "line": b.line_no,
                    "reason": b.reason,
                    **({"file": str(p)} if len(logs) > 1 else {}),
                }
                for p, r in zip(logs, reports, strict=True)
                for b in r.first_bad
            ],
        }
        write_text_atomic(out / "status.json", json_document(status))
        for part in reports:
            if part.bad:
                typer.echo(part.summary())
        typer.echo(
            f"{len(estimates)} estimates in {len(results)} epoch(s), "
            f"{status['determined']} determined -> {out}/estimates.jsonl "
            f"({seconds['total']:.1f} s)"
        )
        left = len(estimates) - sum(1 for e in estimates if e.extra.get("determined"))
        if left and len(results) == 1:
            typer.echo(
                f"{left} node(s) undetermined: `fgloc plan edges CANDIDATES --measured "
                f"{' --measured '.join(map(str, logs))}` plans the links that would fix them"
            )
        if rerun == RerunMode.save and rerun_file is not None:
            claim_file(rerun_file, [*logs, *([plan] if plan else [])])  # a user's file refused
        if rerun != RerunMode.none:
            measures = [m for m in read_log(plan)[0] if isinstance(m, Measure)] if plan else []
            _show(results, records, measures, rerun, rerun_file or out / "network.rrd")


def _show(results, records, measures, mode: RerunMode, path: Path) -> None:  # type: ignore[no-untyped-def]
    from fgloc.core.records import Peer
    from fgloc.systems.locate3d.plan import EdgePlan
    from fgloc.viz.rerun_network import NetworkFrame, show_network_epochs
    from fgloc.viz.rerun_viz import RerunTarget

    plan = EdgePlan(measures, 1, 0.0, sum(1 for m in measures if m.extra.get("critical")))
    frames = []
    for r in results:
        t = r.estimates[0].t if r.estimates else 0.0
        peers = [p for p in records if isinstance(p, Peer) and p.t == t]
        frames.append(NetworkFrame(r, peers, plan if measures else None, (), t))
    show_network_epochs(RerunTarget(mode.value, str(path)), frames)


def simulate_locate3d_cmd(
    out: OutOpt,
    scenario: Annotated[
        str, names_option(locate3d_scenarios, "small, medium or city", many=False)
    ] = "small",
    seed: int = 1,
    profile: Annotated[
        str, names_option(peer_profiles, "noise: clean, typical or harsh", many=False)
    ] = "typical",
    links: Annotated[
        Literal["plan", "all"],
        typer.Option(help="medium/city: what is measured, plan (the edge plan) or all"),
    ] = "plan",
    epochs: Annotated[
        int, typer.Option(help="small: epochs of a second, three nodes walk", min=1, max=3600)
    ] = 10,
    anchors: Annotated[
        int | None,
        typer.Option(
            help="how many nodes are anchors (small: 3 of its 10; medium 4, city 15)", min=0
        ),
    ] = None,
    angles: Annotated[
        Literal["known", "unknown"],
        typer.Option(help="medium/city: candidates say angle_ok (known) or leave it out"),
    ] = "known",
    measure: Annotated[
        Path | None,
        typer.Option(help="medium/city: measure this plan's links (a later round) instead"),
    ] = None,
    walkers: Annotated[
        int, typer.Option(help="small: how many of the others walk", min=0, max=10)
    ] = 3,
    config: CheckedConfigOpt = None,
) -> None:
    """A Locate3D scenario: DIR/log.jsonl (anchors, IMU tilts, peer measurements),
    DIR/truth.jsonl; medium and city also DIR/candidates.jsonl (the feasible links) and
    DIR/plan.jsonl (the measure records the log measured). With `--angles unknown` the plan
    is a first round (`fgloc plan edges`); `--measure PLAN` measures a later round's links,
    half a second on, into DIR/log.jsonl (peers only)."""
    check_config(config)
    from dataclasses import replace

    from fgloc.core.records import Measure
    from fgloc.io.logformat import read_log, write_log
    from fgloc.io.names import LOCATE3D_SIMULATION
    from fgloc.io.outputs import output_folder
    from fgloc.sim.locate3d import network_scenario, small_scenario
    from fgloc.systems.locate3d.plan import plan_edges
    from fgloc.systems.locate3d.rounds import first_round

    if scenario == "small" and (anchors or 0) > 10:
        raise ConfigError(f"--anchors {anchors}: the small room has 10 nodes")
    with output_folder(out, [LOCATE3D_SIMULATION], [measure] if measure else []) as folder:
        group = LOCATE3D_SIMULATION.group
        if scenario == "small":
            anchors = 3 if anchors is None else anchors
            sim = small_scenario(seed, 10, anchors, profile, epochs, walkers)
            truth: list[Record] = [*_anchors(sim.records), *sim.truth]
            for name, rows in (("log.jsonl", sim.records), ("truth.jsonl", truth)):
                folder.add(name, group)
                write_log(out / name, rows)
            typer.echo(
                f"small room, {epochs} epoch(s), {anchors} anchor(s): {len(sim.records)} "
                f"records -> {out}"
            )
            return
        sc = network_scenario(scenario, seed, profile, anchors)
        candidates = sc.candidates()
        if angles == "unknown":
            candidates = [replace(c, angle_ok=None) for c in candidates]
        if measure is not None:
            later = [(m.a, m.b) for m in read_log(measure)[0] if isinstance(m, Measure)]
            folder.add("log.jsonl", group)
            write_log(out / "log.jsonl", sc.later_round().measure(later))
            typer.echo(f"{scenario}: {len(later)} links of {measure} measured -> {out}/log.jsonl")
            return
        folder.add("candidates.jsonl", group)
        write_log(out / "candidates.jsonl", [*sc.records([])[: len(sc.anchors)], *candidates])
        chosen = None
        if links == "plan":
            unknown = angles == "unknown"
            plan = (
                first_round(candidates, sc.anchors)
                if unknown
                else plan_edges(candidates, sc.anchors)
            )
            folder.add("plan.jsonl", group)
            write_log(out / "plan.jsonl", plan.measures)
            chosen = [(m.a, m.b) for m in plan.measures]
        records = sc.records(chosen)
        truth = [*_anchors(records), *sc.truth()]
        for name, rows in (("log.jsonl", records), ("truth.jsonl", truth)):
            folder.add(name, group)
            write_log(out / name, rows)
    typer.echo(
        f"{scenario}: {len(sc.names)} nodes, {len(candidates)} feasible links, "
        f"{len(chosen) if chosen is not None else len(candidates)} measured -> {out}"
    )


def _anchors(records: Iterable[Record]) -> list[Anchor]:
    """The anchor records of a simulated log, for its truth file too: `fgloc eval` leaves
    those nodes out (they are not estimated) rather than counting them as never covered."""
    from fgloc.core.records import Anchor

    return [r for r in records if isinstance(r, Anchor)]


def bench_locate3d_cmd(
    scenario: Annotated[
        str,
        names_option(
            locate3d_bench_scenarios,
            "small, medium, city, free (the room without anchors, over time), a comma list or all",
        ),
    ] = "small",
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    profiles: Annotated[
        str, names_option(peer_profiles, "clean, typical, harsh, a comma list or all")
    ] = "typical",
    methods: Annotated[
        str,
        names_option(
            locate3d_methods,
            "plan, tree, random, range-2n, range-3n, all; blind, rounds (angles unknown)",
        ),
    ] = "plan,tree,random,range-2n,range-3n,all",
    anchors: Annotated[
        int | None,
        typer.Option(help="medium/city: how many nodes are anchors (the scenario's by default)"),
    ] = None,
    rough_spread: Annotated[
        float,
        typer.Option(help="medium/city: log-normal σ of the candidates' rough ranges", min=0.0),
    ] = 0.2,
    config: CheckedConfigOpt = None,
) -> None:
    """Locate3D from no prior layout, per scenario, noise profile and method side by side:
    position and heading error, links measured, nodes determined, NEES, wall time per stage;
    free: a network without anchors over time, its frame held and not."""
    check_config(config)
    from fgloc.bench.locate3d import format_locate3d, locate3d_bench
    from fgloc.sim.locate3d import PEER_PROFILES, SCENARIOS

    names = [*SCENARIOS, "free"] if scenario == "all" else scenario.split(",")
    chosen = methods.split(",")
    noise = list(PEER_PROFILES) if profiles == "all" else profiles.split(",")
    rows = []
    for name in (n for n in names if n != "free"):
        wanted = ["all", "range-only"] if name == "small" else chosen
        rows += locate3d_bench(name, list(seeds), noise, wanted, anchors, rough_spread)
    if rows:
        typer.echo(format_locate3d(rows))
    if "free" in names:
        from fgloc.bench.frames import format_frames, frames_bench

        typer.echo(format_frames(frames_bench(list(seeds), noise)))
