"""`fgloc survey` and `fgloc bench survey`: anchors located from their ranges between each
other, a thin typer layer over `fgloc.pipeline.survey` and `fgloc.bench.survey`;
`fgloc.cli.main` puts them on the app."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt, ConfigOpt, StrictOpt, check_config, declare_inputs
from fgloc.cli.types import IntList, seeds_of, seeds_option
from fgloc.core.errors import ConfigError

if TYPE_CHECKING:
    from fgloc.estimator.survey import Survey
    from fgloc.io.logformat import ReadReport
    from fgloc.pipeline.survey import AnchorRanges


def _ids(text: str | None, what: str, exactly: int | None = None) -> list[str]:
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    if exactly is not None and names and len(names) != exactly:
        raise ConfigError(f"{what}: {exactly} anchor ids separated by commas, got {text!r}")
    return names


def survey_cmd(
    ctx: typer.Context,
    log: Annotated[Path, typer.Argument(metavar="LOG", help="log with ranges between anchors")],
    out: Annotated[
        Path, typer.Option("--out", help="the anchor records to write (.jsonl, or .jsonl.gz)")
    ],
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
    config: ConfigOpt = None,
) -> None:
    """Locate every anchor from the ranges anchors measure between each other (range records
    between anchors, and every overheard TWR exchange's own): OUT holds an anchor record for
    each, with its covariance, for `track --anchors OUT` and `smooth --anchors OUT`. The frame
    comes from three or more known anchors (`--known`) or a declared one (`--frame`); heights
    from near-planar anchors are weak, and with `--heights` they are taken from the log. The
    configuration's `limits` are the reader's."""
    from fgloc.core.config import load_config
    from fgloc.io.folder import write_bytes_atomic
    from fgloc.io.outputs import owned_file
    from fgloc.pipeline.survey import encode_anchors, survey_log

    declare_inputs(ctx, log, config)
    cfg = load_config(config)
    if (known is None) == (frame is None):
        raise ConfigError("give --known A,B,C (three or more anchors) or --frame O,X,P")
    axes = _ids(frame, "--frame", exactly=3)
    if frame is not None and not axes:
        raise ConfigError("--frame: three anchor ids O,X,P separated by commas")
    with owned_file(out, [log]):  # a user's file at OUT is refused before the work
        survey, gathered, report = survey_log(
            log,
            _ids(known, "--known"),
            (axes[0], axes[1], axes[2]) if axes else None,
            strict=strict,
            heights=heights,
            limits=cfg.limits,
        )
        write_bytes_atomic(out, encode_anchors(survey, gz=out.name.endswith(".gz")))
    for line in report_lines(survey, gathered, report):
        typer.echo(line)
    typer.echo(f"-> {out}")


SHOW_AT_MOST = 20  # ids or pairs listed on one line


def report_lines(survey: Survey, gathered: AnchorRanges, report: ReadReport) -> list[str]:
    """What `fgloc survey` says of a survey."""
    lines = [report.summary()]
    lines.append(", ".join(f"{n} {what}" for what, n in sorted(gathered.counts.items())))
    lines.append(
        f"{len(survey.anchors)} anchors from {survey.pairs_used} pairs; range bias "
        f"{survey.bias_m:+.3f} +- {survey.bias_sigma_m:.3f} m, error scale {survey.scale_m:.3f} m; "
        f"reflection {survey.reflection}"
    )
    if survey.flat_sigma_m > 0:
        lines.append(
            f"the anchors stand nearly in one plane: ranges alone leave their heights "
            f"undetermined (at least {survey.flat_sigma_m:.2f} m; give them: --heights)"
        )
    for a, b, misfit in survey.known_misfit[:SHOW_AT_MOST]:
        lines.append(f"known pair {a}-{b}: its ranges say {misfit:+.3f} m from its logged distance")
    for a, b, residual in survey.down_weighted[:SHOW_AT_MOST]:
        why = "longer: NLOS?" if residual > 0 else "shorter: multipath, or a known point off?"
        lines.append(f"pair {a}-{b}: {residual:+.3f} m off the survey ({why}), weighed down")
    if len(survey.down_weighted) > SHOW_AT_MOST:
        lines.append(f"... and {len(survey.down_weighted) - SHOW_AT_MOST} more pairs weighed down")
    undetermined = sorted(m for m, a in survey.anchors.items() if not a.determined)
    rest = undetermined + survey.unreached
    if rest:
        more = f" and {len(rest) - SHOW_AT_MOST} more" if len(rest) > SHOW_AT_MOST else ""
        lines.append(f"undetermined: {', '.join(rest[:SHOW_AT_MOST])}{more}")
    return lines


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
