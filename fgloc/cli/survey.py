"""`fgloc survey` and `fgloc bench survey`: anchors located from their ranges between each
other, a thin typer layer over `fgloc.pipeline.survey` and `fgloc.bench.survey`;
`fgloc.cli.main` puts them on the app."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, StrictOpt, check_config, declare_inputs
from fgloc.cli.types import IntList, seeds_of, seeds_option
from fgloc.core.errors import ConfigError


def _ids(text: str | None, what: str, exactly: int | None = None) -> list[str]:
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    if exactly is not None and names and len(names) != exactly:
        raise ConfigError(f"{what}: {exactly} anchor ids separated by commas, got {text!r}")
    return names


def survey_cmd(
    ctx: typer.Context,
    log: Annotated[Path, typer.Argument(metavar="LOG", help="log with ranges between anchors")],
    out: Annotated[Path, typer.Option("--out", help="the anchor records to write (.jsonl)")],
    known: Annotated[
        str | None,
        typer.Option(help="anchors whose logged positions hold, e.g. A1,A5,A9 (three or more)"),
    ] = None,
    frame: Annotated[
        str | None,
        typer.Option(help="a declared local frame O,X,P: O the origin, X on +x, P in the xy plane"),
    ] = None,
    heights: Annotated[
        bool,
        typer.Option(help="every other anchor's logged height is measured: it holds (5 cm)"),
    ] = False,
    strict: StrictOpt = False,
    config: CheckedConfigOpt = None,
) -> None:
    """Locate every anchor from the ranges anchors measure between each other (range records
    between anchors, and every overheard TWR exchange's own): OUT holds an anchor record for
    each, with its covariance, for `track --anchors OUT` and `smooth --anchors OUT`. The frame
    comes from three or more known anchors (`--known`) or a declared one (`--frame`); heights
    from near-planar anchors are weak, and with `--heights` they are taken from the log."""
    check_config(config)
    from fgloc.io.folder import write_text_atomic
    from fgloc.io.logformat import record_line
    from fgloc.io.outputs import owned_file
    from fgloc.pipeline.survey import anchor_records, survey_log

    declare_inputs(ctx, log, config)
    if (known is None) == (frame is None):
        raise ConfigError("give --known A,B,C (three or more anchors) or --frame O,X,P")
    axes = _ids(frame, "--frame", exactly=3)
    survey, gathered, report = survey_log(
        log,
        _ids(known, "--known"),
        (axes[0], axes[1], axes[2]) if axes else None,
        strict=strict,
        heights=heights,
    )
    text = "".join(record_line(rec) for rec in anchor_records(survey))
    with owned_file(out, [log]):
        write_text_atomic(out, text)
    typer.echo(f"{log}: {report.records} records, {report.bad} bad lines skipped")
    typer.echo(", ".join(f"{n} {what}" for what, n in sorted(gathered.counts.items())))
    undetermined = sorted(m for m, a in survey.anchors.items() if not a.determined)
    typer.echo(
        f"{len(survey.anchors)} anchors from {survey.pairs_used} pairs; range bias "
        f"{survey.bias_m:+.3f} +- {survey.bias_sigma_m:.3f} m, error scale {survey.scale_m:.3f} m; "
        f"reflection {survey.reflection}"
    )
    if survey.flat_sigma_m > 0:
        typer.echo(
            f"the anchors stand nearly in one plane: heights from ranges alone are known to "
            f"{survey.flat_sigma_m:.2f} m at best (give them: --heights)"
        )
    for a, b, residual in survey.down_weighted:
        typer.echo(f"pair {a}-{b}: {residual:+.3f} m off the survey (NLOS?), weighed down")
    if undetermined or survey.unreached:
        typer.echo(f"undetermined: {', '.join(undetermined + survey.unreached)}")
    typer.echo(f"-> {out}")


def bench_survey_cmd(
    seeds: Annotated[IntList, seeds_option()] = seeds_of("2-4"),
    spaces: Annotated[str, typer.Option(help="PnPLoc spaces, comma-separated")] = (
        "atrium,building-l,building-k,office"
    ),
    radio: Annotated[str, typer.Option(help="radio profiles, comma-separated")] = "typical",
    noise: Annotated[
        str | None, typer.Option(help="a TDoA noise family for every arrival (FAMILY[@S])")
    ] = None,
    duration: Annotated[float, typer.Option("--duration-s", min=1.0, help="seconds")] = 20.0,
    levels: Annotated[
        str, typer.Option(help="a pair's range: mixture (its line-of-sight level), median")
    ] = "mixture",
    config: CheckedConfigOpt = None,
) -> None:
    """Anchors surveyed from their own ranges on the PnPLoc simulator, three known: error per
    space, profile and seed, from the ranges alone and with heights given."""
    check_config(config)
    from fgloc.bench.survey import format_survey, format_survey_summary, survey_bench

    kinds = _ids(levels, "--levels")
    if not kinds or any(k not in ("mixture", "median") for k in kinds):
        raise ConfigError(f"--levels {levels!r}: mixture, median or both (comma-separated)")
    rows = survey_bench(
        _ids(spaces, "--spaces"),
        _ids(radio, "--radio"),
        list(seeds),
        duration,
        noise,
        typer.echo,
        kinds,
    )
    typer.echo(format_survey(rows, duration))
    typer.echo(format_survey_summary(rows))
