"""The clock's origin changes nothing: the same log shifted by a constant gives the same
estimates, shifted, online (joint graph and decoupled engine) and batch.

A shift is made exact first: the log is put on the float grid of its largest shifted times,
as a log on a Unix clock is (moving it back to zero then changes no difference of times), so
any difference in the estimates is the estimator's. Each run also draws a random shift (said
in the message when it fails). The hash seed's part is `test_determinism_cli.py`.
"""

from __future__ import annotations

import random
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig, load_config
from fgloc.core.records import Estimate, Record
from fgloc.core.timebase import TIME_EPS_S, grid_index
from fgloc.estimator.rounds import iter_rounds
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import make_smoother, run_online
from tests.helpers import simulated_testbed

TOL_M = 1e-6
GRID_S = 2.0e9  # every shift below lands on this clock's float grid exactly
# the random shift is drawn once per session in the test, not at import: pytest-xdist's
# workers must collect the same test names
RANDOM_SHIFT_S = random.Random().uniform(0.0, GRID_S)
SHIFTS_S: tuple[float | str, ...] = (0.05, 1000.0, 1.7e9, "random")


def _shift(spec: float | str) -> float:
    return RANDOM_SHIFT_S if spec == "random" else float(spec)


def shifted(records: list[Record], shift_s: float) -> list[Record]:
    """Every time in the records on the grid of `GRID_S`, then moved by `shift_s`."""
    out = []
    for r in records:
        change = {
            key: (t + GRID_S) - GRID_S + shift_s
            for key in ("t", "t0")
            if (t := getattr(r, key, None)) is not None
        }
        out.append(replace(r, **change) if change else r)
    return out


@cache
def _log() -> list[Record]:
    return shifted(list(simulated_testbed(seed=2, duration_s=12.0).records), 0.0)


def _config(engine: str) -> EstimatorConfig:
    cfg = load_config()
    return cfg.model_copy(update={"online": cfg.online.model_copy(update={"engine": engine})})


@cache
def _online(engine: str, shift_s: float) -> tuple[Estimate, ...]:
    records = shifted(_log(), shift_s)
    return tuple(run_online(records, _config(engine), ReadReport(), keep_estimates=True).estimates)


def _assert_same(
    a: tuple[Estimate, ...] | list[Estimate],
    b: list[Estimate] | tuple[Estimate, ...],
    shift_s: float,
) -> None:
    assert len(a) == len(b) > 100, f"shift {shift_s!r} s"
    for x, y in zip(a, b, strict=True):
        assert x.id == y.id and abs(y.t - shift_s - x.t) < 1e-6 + abs(shift_s) * 1e-15
        gap = float(np.linalg.norm(np.subtract(x.xyz, y.xyz)))
        assert gap < TOL_M, f"shift {shift_s!r} s: {x.id} at {x.t:.3f} s {gap:.3g} m off"


# the joint graph takes every shift; the decoupled engine (slower) the largest and a random one
CASES = [("joint", s) for s in SHIFTS_S] + [("decoupled", 1.7e9), ("decoupled", "random")]


@pytest.mark.parametrize(("engine", "shift_s"), CASES)
def test_online_estimates_are_the_same_shifted(engine: str, shift_s: float | str) -> None:
    shift = _shift(shift_s)
    _assert_same(_online(engine, 0.0), list(_online(engine, shift)), shift)


@cache
def _batch(shift_s: float) -> list[Estimate]:
    return make_smoother(load_config()).smooth(shifted(_log(), shift_s)).estimates


@pytest.mark.parametrize("shift_s", [0.05, 1.7e9])
def test_batch_estimates_are_the_same_shifted(shift_s: float | str) -> None:
    shift_s = _shift(shift_s)
    _assert_same(_batch(0.0), _batch(shift_s), shift_s)


def test_a_time_on_a_cell_edge_up_to_clock_rounding_starts_that_cell() -> None:
    origin = 0.013
    for shift in (0.0, 0.05, 1.7e9):
        t0 = origin + shift
        assert grid_index(t0 + 1.0 - 1e-12, t0, 1.0) == 1.0
        assert grid_index(t0 + 1.0 - 2 * TIME_EPS_S, t0, 1.0) == 0.0
    assert grid_index(1e308, -1e308, 0.1) == np.inf


def test_rounds_cut_a_shifted_log_at_the_same_records() -> None:
    base = [len(r) for r in iter_rounds(_log(), 1 / 6)]
    for shift in (0.05, 0.1, 1.7e9):
        assert [len(r) for r in iter_rounds(shifted(_log(), shift), 1 / 6)] == base
