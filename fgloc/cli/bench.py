"""The benchmarks of the estimator (`fgloc bench trackio`, `turns`, `pnploc`, `scale`, `logs`,
`fuzz`, `memory`, `outliers`, `chunks`, `uav`, `badinput`, `kept`, `speed`): option parsing,
then one call into `fgloc.bench`, whose table is printed."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from fgloc.cli.common import CheckedConfigOpt, ConfigOpt, check_config
from fgloc.cli.types import (
    IntList,
    RadioOpt,
    RadiosOpt,
    counts_of,
    counts_option,
    duration_option,
    names_option,
    pnploc_methods,
    seeds_of,
    seeds_option,
    space_choices,
)
from fgloc.core.errors import ConfigError


def bench_trackio(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 120.0,
    batch_s: Annotated[
        float, typer.Option("--batch-s", help="a long batch run, s (0 skips)", min=0)
    ] = 7200.0,
    radio: RadiosOpt = "typical",
    config: ConfigOpt = None,
    methods: Annotated[
        str, typer.Option(help="a comma list of naive, trackio, fgloc-online, ... or all")
    ] = "all",
) -> None:
    """Naive multilateration, TrackIO's solver, fgloc online and batch, side by side."""
    from fgloc.bench.trackio import (
        METHODS,
        accuracy_bench,
        format_accuracy,
        format_targets,
        long_batch_bench,
    )
    from fgloc.core.config import load_config

    chosen = METHODS if methods == "all" else tuple(m.strip() for m in methods.split(","))
    if unknown := [m for m in chosen if m not in METHODS]:
        raise ConfigError(f"unknown method '{unknown[0]}': use {', '.join(METHODS)} or all")
    cfg = load_config(config)
    seed_list = list(seeds)
    typer.echo(f"TrackIO testbed, seeds {seeds}, {duration:.0f} s each")
    stats = accuracy_bench(seed_list, duration, cfg, chosen, log=typer.echo, radio=radio)
    typer.echo(format_accuracy(stats))
    typer.echo("\n" + format_targets(stats))
    if batch_s > 0:
        hours = batch_s / 3600.0
        sim_s, smooth_s, n = long_batch_bench(hours, cfg)
        typer.echo(
            f"batch smoothing of {hours:g} h of the nine-node testbed ({n} records): "
            f"{smooth_s:.1f} s (simulating it took {sim_s:.1f} s)"
        )


def bench_turns(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: RadiosOpt = "all",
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


def bench_pnploc(
    space: Annotated[
        str, names_option(space_choices, "atrium, building-l, building-k, a comma list or all")
    ] = "all",
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: RadiosOpt = "all",
    tags: Annotated[
        int, typer.Option(help="instead: this many tags' filters updated at the schedule's rate")
    ] = 0,
    workers: Annotated[
        IntList, counts_option("with --tags: worker counts, a comma list")
    ] = counts_of("1,2"),
    methods: Annotated[
        str, names_option(pnploc_methods, "a comma list of the rows, or all")
    ] = "all",
    noise: Annotated[
        str,
        typer.Option(
            help="TDoA noise families FAMILY[@STRENGTH], a comma list, all, tuning (all but "
            "heldout), or profile (the radio profile's own)"
        ),
    ] = "profile",
    config: ConfigOpt = None,
) -> None:
    """The paper's per-epoch LM and fgloc online, each without and with anchor selection,
    and fgloc's tag filter; with --tags, how many tags the tag filter keeps up with."""
    from fgloc.bench.pnploc import METHODS, format_pnploc, format_selection, pnploc_bench
    from fgloc.core.config import load_config
    from fgloc.sim.pnploc_noise import noise_specs
    from fgloc.world.radio import radio_names
    from fgloc.world.spaces import space_names

    spaces = space_names(space)
    radio_names(radio)
    noises = noise_specs(noise)
    cfg = load_config(config)
    if tags:
        from fgloc.bench.pnploc import format_tag_scale, tag_scale_bench

        worker_counts = list(workers)
        typer.echo(f"{tags} tags in the atrium, {duration:.0f} s, workers {workers}")
        typer.echo(format_tag_scale(tag_scale_bench(tags, worker_counts, duration, cfg)))
        return
    typer.echo(f"PnPLoc deployments, seeds {seeds}, {duration:.0f} s each")
    rows = list(METHODS) if methods == "all" else methods.split(",")
    results = pnploc_bench(
        spaces, radio, list(seeds), duration, cfg, methods=rows, log=typer.echo, noises=noises
    )
    typer.echo(format_pnploc(results))
    if selection := format_selection(results):
        typer.echo("\n" + selection)


def bench_scale(
    nodes: Annotated[IntList, counts_option("node counts, comma separated")] = counts_of(
        "9,50,200,500,1000"
    ),
    duration: Annotated[float, duration_option("seconds of log per node count")] = 30.0,
    workers: Annotated[IntList, counts_option("decoupled: worker counts")] = counts_of("1,2"),
    joint_max: Annotated[
        int, typer.Option(help="the joint graph up to this many nodes", min=0)
    ] = 50,
    batch_s: Annotated[
        float, typer.Option("--batch-s", help="batch log, s (0 skips)", min=0)
    ] = 300.0,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1"),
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
    for seed in seeds:
        rows = online_scale_bench(counts, duration, cfg, worker_counts, joint_max, seed, typer.echo)
        typer.echo(format_online_scale(rows, cfg.online.round_period_s))
        if batch_s > 0:
            batch = batch_scale_bench(batch_s, cfg, worker_counts, seed, typer.echo)
            typer.echo(format_batch_scale(batch, cfg.batch.chunk_s or 60.0))


def bench_logs(
    seeds: Annotated[IntList, seeds_option("the simulated logs' seeds, 1-N")] = seeds_of("1-10"),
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

    count = len(seeds)
    if list(seeds) != list(range(1, count + 1)):
        raise ConfigError(f"--seeds: bench logs smooths seeds 1-N, not '{seeds}'")
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        rows = many_logs_bench(
            count, duration, load_config(config), Path(tmp), address=address, log=typer.echo
        )
    typer.echo(format_many_logs(rows, duration))


def bench_fuzz(
    inputs: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="mutated inputs, one mutated line each (readers: default 100000; extreme: "
            "a seeded sample, default 400 of the about 1070 there are, all if more)",
        ),
    ] = None,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("0"),
    mode: Annotated[
        Literal["readers", "extreme"],
        typer.Option(
            help="readers: every log reader on mutated lines; extreme: extreme finite values "
            "in every numeric field through the whole track path (reader, online, batch)",
        ),
    ] = "readers",
    config: CheckedConfigOpt = None,
) -> None:
    """Fuzz the log readers (or, `--mode extreme`, the track path); exit 1 on any untyped
    exception (extreme: also invalid JSON out, or a peak memory over 2x the clean run's)."""
    check_config(config)
    if mode == "extreme":
        from fgloc.bench.fuzz_extreme import DEFAULT_INPUTS, fuzz_extreme

        passed = True
        for seed in seeds:
            extreme = fuzz_extreme(inputs or DEFAULT_INPUTS, seed=seed, log=typer.echo)
            typer.echo(extreme.summary())
            passed = passed and extreme.passed
        if not passed:
            raise typer.Exit(1)
        return
    from fgloc.bench.fuzz import fuzz_log_reader

    failed = False
    for seed in seeds:
        report = fuzz_log_reader(inputs or 100_000, seed=seed)
        typer.echo(report.summary())
        failed = failed or bool(report.untyped or report.invariant)
    if failed:
        raise typer.Exit(1)


def bench_memory(
    short_s: Annotated[float, duration_option("the short log, s", "--short-s")] = 600.0,
    long_s: Annotated[float, duration_option("the long log, s", "--long-s")] = 7200.0,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("7"),
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", help="where the temporary logs go")
    ] = None,
    config: CheckedConfigOpt = None,
) -> None:
    """Peak RSS of `fgloc track` over a short and a long simulated log (goal: within 10 %)."""
    check_config(config)
    from fgloc.bench.reliability import format_memory, memory_bench

    for seed in seeds:
        result = memory_bench((short_s, long_s), seed, work_dir, log=typer.echo)
        typer.echo(format_memory(result))


def bench_outliers(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-3"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: RadioOpt = "typical",
    share: Annotated[float, typer.Option(help="share of ranges that are gross outliers")] = 0.05,
    config: ConfigOpt = None,
) -> None:
    """Online and batch error with the profile's outliers and with a share of +3..20 m ones."""
    from fgloc.bench.reliability import format_outliers, outlier_bench
    from fgloc.core.config import load_config

    cfg = load_config(config)
    result = outlier_bench(list(seeds), duration, cfg, radio, share, log=typer.echo)
    typer.echo(format_outliers(result))


def bench_chunks(
    duration: Annotated[float, duration_option("seconds of log")] = 300.0,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("4"),
    radio: RadioOpt = "typical",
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
    cfg = load_config(config)
    for seed in seeds:
        rows = chunk_bench(
            duration, seed, radio, chunk_s, overlap_s, counts, cfg, whole, typer.echo
        )
        typer.echo(format_chunks(rows, chunk_s, overlap_s))


def bench_speed(
    durations: Annotated[
        IntList, counts_option("log lengths of the nine-node testbed, s, comma separated")
    ] = counts_of("120,600,1800"),
    whole_max_s: Annotated[
        float,
        typer.Option(
            "--whole-max-s", help="also with iSAM2 over the whole history up to this long, s"
        ),
    ] = 600.0,
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1"),
    config: ConfigOpt = None,
) -> None:
    """Speed targets beside their plain-GTSAM floor: the whole-log batch smoother's time,
    records/s at the start and end of the log, and accuracy per class."""
    from fgloc.bench.speed import batch_speed_bench, format_batch_speed
    from fgloc.core.config import load_config

    cfg = load_config(config)
    for seed in seeds:
        rows = batch_speed_bench([float(d) for d in durations], cfg, whole_max_s, seed, typer.echo)
        typer.echo(format_batch_speed(rows))


def bench_uav(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-5"),
    duration: Annotated[float, duration_option("seconds per seed")] = 60.0,
    radio: RadioOpt = "harsh",
    tau_s: Annotated[float, typer.Option("--tau-s", help="Gauss-Markov time, s")] = 30.0,
    config: ConfigOpt = None,
) -> None:
    """The UAV alone (beacons and GPS): GPS error as a random walk vs Gauss-Markov."""
    from fgloc.bench.uav import format_uav, uav_bench
    from fgloc.core.config import load_config

    rows = uav_bench(list(seeds), duration, radio, tau_s, load_config(config), typer.echo)
    typer.echo(format_uav(rows, radio))


def bench_badinput(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("1-3"),
    duration: Annotated[float, duration_option("seconds per seed (at least 90)")] = 120.0,
    cases: Annotated[
        str, typer.Option(help="only the cases whose names contain one of these (comma list)")
    ] = "",
    config: ConfigOpt = None,
) -> None:
    """Bad input (issue 24): a motion model too tight or too loose, an anchor off its survey,
    a GPS jump, a link NLOS for a minute, a node back elsewhere after a silence: is each
    reported for its node, and are the others unaffected?"""
    from fgloc.bench.badinput import badinput_bench, format_badinput
    from fgloc.core.config import load_config

    if duration < 90.0:
        raise ConfigError(f"--duration-s {duration:g}: the cases need at least 90 s")
    only = [c.strip() for c in cases.split(",") if c.strip()]
    rows = badinput_bench(list(seeds), duration, load_config(config), typer.echo, only)
    typer.echo(format_badinput(rows, list(seeds), duration))


def bench_kept(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("103"),
    duration: Annotated[float, duration_option("seconds per seed (at least 120)")] = 600.0,
    radio: RadiosOpt = "families",
    config: ConfigOpt = None,
) -> None:
    """Information kept (issue 24): a static node's online error in the last minute of a long
    log against at 40-60 s, and the common-mode part of each, per profile."""
    from fgloc.bench.kept import format_kept, kept_bench
    from fgloc.core.config import load_config

    if duration < 120.0:
        raise ConfigError(f"--duration-s {duration:g}: the last minute must follow 60 s")
    rows = kept_bench(list(seeds), duration, load_config(config), radio, typer.echo)
    typer.echo(format_kept(rows, duration))


def _plaza_choices(kind: str) -> tuple[str, ...]:
    from fgloc.bench import plaza

    return tuple(plaza.DECLARED) if kind == "declared" else plaza.LOGS


def bench_plaza(
    declared: Annotated[
        str,
        names_option(
            lambda: _plaza_choices("declared"),
            "declared sigmas: import, gtsam (its example's), x0.1, x10 (of the import's), or all",
        ),
    ] = "import,gtsam,x0.1,x10",
    logs: Annotated[
        str, names_option(lambda: _plaza_choices("logs"), "plaza1, plaza2, or all")
    ] = "plaza1,plaza2",
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="folder of the imported logs (datasets/plaza)")
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """The real Plaza logs under other declared sigmas: error and in95 with each type's
    sigma scale fitted (variance components) and as declared, in one run."""
    from fgloc.bench.plaza import plaza_bench
    from fgloc.core.config import load_config

    def chosen(text: str, kind: str) -> list[str]:
        return list(_plaza_choices(kind)) if text == "all" else text.split(",")

    folder = data_dir or Path(__file__).resolve().parents[2] / "datasets" / "plaza"
    cfg = load_config(config)
    plaza_bench(folder, cfg, chosen(logs, "logs"), chosen(declared, "declared"), typer.echo)


def _lias_choices(kind: str) -> tuple[str, ...]:
    from fgloc.bench import lias

    return lias.RUNS if kind == "runs" else lias.VARIANTS


def bench_lias(
    runs: Annotated[
        str, names_option(lambda: _lias_choices("runs"), "mid, fast, or all")
    ] = "mid,fast",
    variants: Annotated[
        str,
        names_option(
            lambda: _lias_choices("variants"), "calibrated, declared, uncalibrated, online, or all"
        ),
    ] = "calibrated,declared,uncalibrated,online",
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="folder of the imported logs (datasets/lias)")
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """The real LIAS trolley (three tags on one body): error, heading and in95 with the range
    biases in the graph, with the declared sigmas, without calibration, and online, in one
    run."""
    from fgloc.bench.lias import lias_bench
    from fgloc.core.config import load_config

    def chosen(text: str, kind: str) -> list[str]:
        return list(_lias_choices(kind)) if text == "all" else text.split(",")

    folder = data_dir or Path(__file__).resolve().parents[2] / "datasets" / "lias"
    lias_bench(
        folder, load_config(config), chosen(runs, "runs"), chosen(variants, "variants"), typer.echo
    )
