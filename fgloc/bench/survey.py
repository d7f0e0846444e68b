"""`fgloc bench survey`: anchors that survey themselves (issue 26 item 6) on the PnPLoc
simulator, per space, radio profile (or TDoA noise family) and seed: three anchors known (the
three that span the largest horizontal triangle, as a surveyor would pick corners), every
other one located from the anchors' own two-way ranges, from the ranges alone and with every
anchor's height given (`--heights`), each pair's range its line-of-sight level (`mixture`)
or, for comparison, its median (`--levels mixture,median`). Errors are against the
simulator's true positions; in95 is the share of anchors inside their 95 % ellipsoid.
Nothing here was tuned on seeds >= 2."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from fgloc.bench.harness import Col, table
from fgloc.estimator.survey import SurveyConfig
from fgloc.pipeline.survey import anchor_errors, survey_records
from fgloc.sim.pnploc import PnplocScenario, simulate_pnploc

CHI2_3D_95 = float(chi2.ppf(0.95, 3))
MODES = ("ranges", "heights")
TUNED_ON = "1"


@dataclass(frozen=True)
class SurveyRow:
    space: str
    radio: str
    seed: int
    mode: str
    levels: str
    anchors: int
    pairs: int
    bias_m: float
    scale_m: float
    xy_p50: float
    xy_max: float
    d3_p50: float
    d3_max: float
    in95: float
    decided: str
    wall_s: float


def corners(anchors: dict[str, tuple[float, float, float]]) -> list[str]:
    """The three anchors whose horizontal triangle is the largest (ties: by name)."""
    best, area = [], -1.0
    for trio in itertools.combinations(sorted(anchors), 3):
        a, b, c = (np.asarray(anchors[m][:2]) for m in trio)
        u, w = b - a, c - a
        s = 0.5 * abs(float(u[0] * w[1] - u[1] * w[0]))
        if s > area + 1e-9:
            best, area = list(trio), s
    return best


def survey_bench(
    spaces: Sequence[str],
    radios: Sequence[str],
    seeds: Sequence[int],
    duration_s: float,
    noise: str | None = None,
    log: Callable[[str], None] = lambda _: None,
    levels: Sequence[str] = ("mixture",),
) -> list[SurveyRow]:
    rows = []
    for space, radio, seed in itertools.product(spaces, radios, seeds):
        sc = PnplocScenario(
            seed=seed,
            space=space,
            radio=radio,
            duration_s=duration_s,
            noise=noise,
        )
        out = simulate_pnploc(sc)
        truth = {m: np.asarray(p, dtype=float) for m, p in out.space.anchors.items()}
        known = corners(out.space.anchors)
        for mode, level in itertools.product(MODES, levels):
            cfg = SurveyConfig(pair_levels=level)  # type: ignore[arg-type]
            start = time.perf_counter()
            survey, _ = survey_records(out.overheard, known, config=cfg, heights=mode == "heights")
            wall = time.perf_counter() - start
            err = {m: e for m, e in anchor_errors(survey, truth).items() if m not in known}
            xy = np.array([np.hypot(e[0], e[1]) for e in err.values()])
            d3 = np.array([np.linalg.norm(e) for e in err.values()])
            inside = [
                float(e @ np.linalg.solve(survey.anchors[m].cov, e)) <= CHI2_3D_95
                for m, e in err.items()
            ]
            label = radio if noise is None else f"{radio}+{noise}"
            rows.append(
                SurveyRow(
                    space,
                    label,
                    seed,
                    mode,
                    level,
                    len(survey.anchors),
                    survey.pairs_used,
                    survey.bias_m,
                    survey.scale_m,
                    float(np.median(xy)),
                    float(xy.max()),
                    float(np.median(d3)),
                    float(d3.max()),
                    100.0 * float(np.mean(inside)),
                    "yes" if survey.decided else "no",
                    wall,
                )
            )
            log(f"{space} {label} seed {seed} {mode} {level}: 3-D median {rows[-1].d3_p50:.3f} m")
    return rows


def format_survey(rows: Sequence[SurveyRow], duration_s: float) -> str:
    cols = [
        Col("space", 11, align="<"),
        Col("radio", 16, align="<", before=" "),
        Col("seed", 5),
        Col("mode", 8, before=" "),
        Col("levels", 8, before=" "),
        Col("anchors", 8),
        Col("pairs", 6),
        Col("bias m", 8, "+.3f"),
        Col("scale m", 8, ".3f"),
        Col("xy p50", 7, ".3f", group="error m (unknown anchors)"),
        Col("xy max", 7, ".3f", group="error m (unknown anchors)"),
        Col("3D p50", 7, ".3f", group="error m (unknown anchors)"),
        Col("3D max", 7, ".3f", group="error m (unknown anchors)"),
        Col("in95", 6, ".0f"),
        Col("mirror", 7),
        Col("wall s", 7, ".2f"),
    ]
    data = [
        [
            r.space,
            r.radio,
            r.seed,
            r.mode,
            r.levels,
            r.anchors,
            r.pairs,
            r.bias_m,
            r.scale_m,
            r.xy_p50,
            r.xy_max,
            r.d3_p50,
            r.d3_max,
            r.in95,
            r.decided,
            r.wall_s,
        ]
        for r in rows
    ]
    title = [
        f"Anchor survey (issue 26 item 6), {duration_s:g} s of the anchors' own TWR, three "
        "known (target: every anchor within 0.05 m); mirror: the reflection through the known "
        f"anchors' plane decided (by the ranges or the heights); tuned on seed {TUNED_ON}"
    ]
    return table(cols, data, title)


def format_survey_summary(rows: Sequence[SurveyRow]) -> str:
    """One line per space, profile, mode and pair levels: the seeds' 3-D medians, the worst
    seed's largest error, the median horizontal median, in95 over the seeds, the biases."""
    groups: dict[tuple[str, str, str, str], list[SurveyRow]] = {}
    for r in rows:
        groups.setdefault((r.space, r.radio, r.mode, r.levels), []).append(r)
    cols = [
        Col("space", 11, align="<"),
        Col("radio", 16, align="<", before=" "),
        Col("mode", 8, before=" "),
        Col("levels", 8, before=" "),
        Col("3D p50 per seed", 22, before=" "),
        Col("3D max", 7, ".3f"),
        Col("xy p50", 7, ".3f"),
        Col("in95", 6, ".0f"),
        Col("bias m per seed", 24, before=" "),
    ]
    data = [
        [
            *key,
            " / ".join(f"{r.d3_p50:.3f}" for r in group),
            max(r.d3_max for r in group),
            float(np.median([r.xy_p50 for r in group])),
            float(np.mean([r.in95 for r in group])),
            " / ".join(f"{r.bias_m:+.3f}" for r in group),
        ]
        for key, group in groups.items()
    ]
    title = [
        "Over the seeds: each seed's 3-D median, the largest error of any seed, the seeds'"
        " median horizontal median, in95 over the seeds (%), each seed's range bias"
    ]
    return table(cols, data, title)
