"""Finite but absurd values: skipped by the reader's plausibility bands (counted by reason, an
error under --strict), never a crash, never unbounded memory, never NaN written (issue 22)."""

from __future__ import annotations

import io
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgloc.bench.fuzz_extreme import (
    EXTREMES,
    MAX_MEMORY_RATIO,
    base_log,
    fuzz_extreme,
    numeric_paths,
    run_track,
    with_value,
)
from fgloc.core.config import config_yaml, load_config
from fgloc.core.errors import LogFormatError, RecordError
from fgloc.core.reasons import Skip, implausible
from fgloc.core.records import Estimate
from fgloc.estimator import initialize
from fgloc.estimator.initialize import Aperture, solve_lv
from fgloc.io.logformat import (
    DEFAULT_LIMITS,
    ReadReport,
    finite_estimates,
    iter_records,
    read_log,
    record_line,
    record_to_json,
    write_records,
)
from fgloc.io.writers import status_document

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


def _read(lines: list[str], strict: bool = False, **kw: object) -> tuple[list, ReadReport]:
    report = ReadReport("<test>")
    return list(iter_records(lines, report, strict=strict, **kw)), report  # type: ignore[arg-type]


ANCHOR = '{"type":"anchor","id":"a1","xyz":[0,0,0]}'

# (a line with one absurd value, the knob named in the reason)
ABSURD = [
    ('{"type":"range","t":1,"a":"u","b":"a1","range":4294967.295}', "max_range_m"),
    ('{"type":"range","t":1,"a":"u","b":"a1","range":1e20}', "max_range_m"),
    ('{"type":"range","t":1,"a":"u","b":"a1","range":5.0,"sigma":1e200}', "max_sigma_m"),
    ('{"type":"range","t":1,"a":"u","b":"a1","range":5.0,"sigma":1e-9}', "min_sigma_m"),
    ('{"type":"fix","t":1,"id":"u","xyz":[1,2,3],"sigma":1e200}', "max_sigma_m"),
    ('{"type":"fix","t":1,"id":"u","xyz":[1,2,3],"sigma":[1,1,1e200]}', "max_sigma_m"),
    ('{"type":"fix","t":1,"id":"u","xyz":[1e300,2,3],"sigma":3}', "max_coord_m"),
    ('{"type":"altitude","t":1,"id":"u","z":1e300}', "max_height_m"),
    ('{"type":"altitude","t":1,"id":"u","z":1e6}', "max_height_m"),
    ('{"type":"altitude","t":1,"id":"u","z":7.6,"sigma":1e200}', "max_sigma_m"),
    ('{"type":"anchor","id":"a2","xyz":[1,2,1e300]}', "max_height_m"),
    ('{"type":"anchor","id":"a2","xyz":[1,2,3],"sigma":1e-30}', "min_sigma_m"),
    ('{"type":"peer","t":1,"a":"u","b":"v","range":2e4}', "max_range_m"),
    ('{"type":"peer","t":1,"a":"u","b":"v","range":2,"azimuth":90}', "max_angle_rad"),
    ('{"type":"peer","t":1,"a":"u","b":"v","range":2,"sigma_angle":1e-300}', "min_sigma_rad"),
    ('{"type":"attitude","t":1,"id":"u","roll":0,"pitch":0,"sigma":1e200}', "max_sigma_rad"),
    ('{"type":"odometry","t0":0,"t":1,"id":"u","delta":[1e200,0,0]}', "max_coord_m"),
    ('{"type":"tdoa","t":1,"tag":"g","a":"a1","b":"a2","tdoa":-1e20}', "max_range_m"),
    (
        '{"type":"twr_overheard","t":1,"tag":"g","a":"a1","b":"a2","ra":5,"da":1e-3,"rb":1e-3,'
        '"db":1e-3,"rt1":1e-3,"rt2":1e-3}',
        "max_interval_s",
    ),
    ('{"type":"range","t":1,"a":"u","b":"a1","range":5,"rx_dbm":-1e300}', "max_abs_rx_dbm"),
    ('{"type":"camera_track","t":1,"camera":"c","track":"1","xyz":[0,0,1e20]}', "max_height_m"),
    ('{"type":"candidate","a":"u","b":"v","range_est":1e20}', "max_range_m"),
]


@pytest.mark.parametrize(("line", "knob"), ABSURD)
def test_an_absurd_value_is_a_bad_line_counted_by_reason(line: str, knob: str) -> None:
    records, report = _read([ANCHOR, line, ANCHOR.replace("a1", "a3")])
    assert len(records) == 2 and report.bad == 1
    assert report.first_bad[0].line_no == 2
    (reason,) = report.by_reason
    assert reason.startswith("implausible ") and knob in reason
    with pytest.raises(LogFormatError, match=r"<test>:2: implausible"):
        _read([ANCHOR, line], strict=True)


def test_the_bands_are_the_configs_limits_section() -> None:
    cfg = load_config(limits={"max_range_m": 50.0})
    line = '{"type":"range","t":1,"a":"u","b":"a1","range":60}'
    assert _read([line])[1].bad == 0
    assert _read([line], limits=cfg.limits)[1].by_reason == {
        implausible("range", "range", "max_range_m"): 1
    }
    assert load_config().limits.max_range_m == DEFAULT_LIMITS.max_range_m
    assert "limits:\n  max_range_m: 10000.0" in config_yaml(load_config())


def test_an_exact_anchor_and_in_band_values_are_kept() -> None:
    lines = [
        '{"type":"anchor","id":"a2","xyz":[99999,-99999,9999],"sigma":0}',
        '{"type":"range","t":1,"a":"u","b":"a1","range":9999.0,"sigma":1e-4}',
        '{"type":"peer","t":1,"a":"u","b":"v","range":0,"azimuth":-6.28,"elevation":1.6}',
        '{"type":"truth","t":1,"id":"u","xyz":[0,0,0],"yaw":100.0}',  # fgloc's own, unwrapped
    ]
    assert _read(lines)[1].bad == 0


@pytest.mark.parametrize(
    "path",
    [
        "plaza/plaza1/log.jsonl.gz",
        "plaza/plaza2/log.jsonl.gz",
        "plaza/plaza1/truth.jsonl.gz",
        "trackio-sim/log.jsonl.gz",
        "trackio-sim/truth.jsonl.gz",
    ],
)
def test_the_default_bands_keep_every_line_of_the_data_sets(path: str) -> None:
    records, report = read_log(DATASETS / path)
    assert records and report.bad == 0


def test_the_default_bands_keep_every_simulated_line() -> None:
    for name in ("trackio", "pnploc"):
        assert _read(list(base_log(name)))[1].bad == 0, name


# ---------------------------------------------------------------------------------------------
# the entry's grid search


def _reference_grid(ap: Aperture, z_fixed: float | None) -> list[np.ndarray]:
    """The grid search as it was before the cap (c07515a), for ranges under it."""
    center = ap.world_c.mean(axis=0)
    reach = float(ap.range_m.max()) + 2.0
    axis = np.arange(-reach, reach + 1.0, 1.0)
    gx, gy = np.meshgrid(center[0] + axis, center[1] + axis, indexing="ij")
    z = z_fixed if z_fixed is not None else float(center[2])
    cells = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    dist = np.linalg.norm(cells[:, None, :] - ap.world_c[None, :, :], axis=2)
    r = (dist - ap.range_m[None, :]) / ap.sigma_m[None, :]
    cost = np.sum(np.sqrt(1.0 + r * r) - 1.0, axis=1)
    picked: list[np.ndarray] = []
    open_cells = np.ones(len(cells), dtype=bool)
    while len(picked) < 4 and open_cells.any():
        best = int(np.argmin(np.where(open_cells, cost, np.inf)))
        picked.append(cells[best])
        open_cells &= np.linalg.norm(cells[:, :2] - cells[best, :2], axis=1) > 3.0
    return picked


def _aperture(rng: np.random.Generator, m: int, max_range: float) -> Aperture:
    return Aperture(
        np.sort(rng.uniform(0, 3, m)),
        rng.uniform(-60, 60, (m, 3)),
        rng.uniform(0.1, max_range, m),
        rng.uniform(0.05, 0.5, m),
    )


@pytest.mark.parametrize(("m", "max_range"), [(5, 10.0), (40, 90.0), (300, 60.0), (20, 250.0)])
def test_the_grid_is_todays_under_the_cap(m: int, max_range: float) -> None:
    rng = np.random.default_rng(m)
    for z in (None, 7.6):
        ap = _aperture(rng, m, max_range)
        got, want = initialize._grid_minima(ap, z), _reference_grid(ap, z)
        assert len(got) == len(want)
        assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


@pytest.mark.parametrize("longest", [1e3, 1e4, 4294967.295, 1e20, 1e300])
def test_one_long_range_costs_a_bounded_grid(longest: float) -> None:
    rng = np.random.default_rng(1)
    ap = _aperture(rng, 30, 20.0)
    ap.range_m[7] = longest
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    started = time.perf_counter()
    starts = initialize._grid_minima(ap, None)
    assert 1 <= len(starts) <= initialize.GRID_CANDIDATES
    assert time.perf_counter() - started < 30.0  # generous: about 0.3 s
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 500  # 1 km alone took 3.4 GB before the cap
    solve_lv(ap, 1.5, static=True)  # a solution, or None (1e300 overflows every start)


def test_a_non_finite_range_gives_no_grid_start() -> None:
    ap = _aperture(np.random.default_rng(2), 10, 20.0)
    ap.range_m[0] = math.inf
    assert initialize._grid_minima(ap, None) == []


# ---------------------------------------------------------------------------------------------
# a clock that jumps back


def _timed(t: float) -> str:
    return f'{{"type":"range","t":{t},"a":"u","b":"a1","range":5.0}}'


def test_a_jump_back_in_time_is_one_warning() -> None:
    lines = [ANCHOR] + [_timed(t) for t in range(20)] + [_timed(t - 1000.0 + 19) for t in range(8)]
    records, report = _read(lines)
    assert len(records) == 21 and report.bad == 8
    assert report.by_reason == {Skip.OUT_OF_ORDER: 8}
    assert report.warnings == [
        "time jumps back 1000.000 s at line 22: 8 lines from there dropped as out of order "
        "(a clock reset, or logs joined?)"
    ]
    assert "warning: time jumps back 1000.000 s at line 22" in report.summary()
    doc = status_document([], {}, report, {})
    assert doc["read"]["warnings"] == report.warnings


def test_a_jump_back_ends_where_the_log_catches_up() -> None:
    lines = [_timed(t) for t in range(10)] + [_timed(t) for t in range(4)] + [_timed(10.0)]
    _, report = _read(lines)
    assert report.bad == 4  # t = 0..3 after t = 9; t = 10 ends the run
    assert len(report.warnings) == 1 and "back 9.000 s at line 11: 4 lines" in report.warnings[0]


def test_one_late_line_is_no_warning() -> None:
    lines = [_timed(t) for t in range(10)] + [_timed(2.0)] + [_timed(t) for t in range(10, 14)]
    _, report = _read(lines)
    assert report.bad == 1 and report.warnings == []


# ---------------------------------------------------------------------------------------------
# no NaN written


def test_an_estimate_never_carries_nan_into_json() -> None:
    nan_cov = ((math.nan, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    est = Estimate(1.0, "u", (1.0, 2.0, 3.0), cov=nan_cov, vel=(math.inf, 0.0, 0.0))
    assert record_to_json(est) == {"type": "estimate", "t": 1.0, "id": "u", "xyz": [1.0, 2.0, 3.0]}
    json.loads(record_line(est), parse_constant=_no_constant)
    lost = Estimate(1.0, "u", (math.nan, 2.0, 3.0))
    with pytest.raises(RecordError, match="non-finite 'xyz'"):
        record_line(lost)
    kept, dropped = finite_estimates([est, lost])
    assert kept == [est] and dropped == 1
    with pytest.raises(RecordError, match="non-finite"):
        write_records(io.StringIO(), [Estimate(1.0, "u", (0.0, 0.0, 0.0), extra={"g": math.nan})])


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} in the output")


# ---------------------------------------------------------------------------------------------
# the whole track path


def _mutated(kind: str, field: str, value: float | int, log: str = "trackio") -> list[bytes]:
    lines = list(base_log(log))
    i = next(i for i, line in enumerate(lines) if json.loads(line)["type"] == kind)
    path = next(p for p in numeric_paths(json.loads(lines[i])) if p[0] == field)
    lines[i] = with_value(lines[i], path, value)
    return lines


@pytest.mark.parametrize(
    ("kind", "field", "value"),
    [
        ("range", "sigma", 1e200),  # OverflowError before
        ("fix", "sigma", 1e200),  # "indeterminant system", then NaN covariances
        ("altitude", "z", 1e300),  # ValueError
        ("fix", "xyz", 1e300),
        ("range", "range", 1e20),
        ("range", "range", 9999.0),  # within the band: the grid is capped
    ],
)
def test_the_issues_values_run_through_track_cleanly(kind: str, field: str, value: float) -> None:
    outcome = run_track(_mutated(kind, field, value), batch=False)
    assert outcome.untyped is None and outcome.typed is None
    assert outcome.invalid_json == 0 and outcome.estimates > 0


def test_one_range_of_a_kilometre_costs_no_more_than_twice_the_memory() -> None:
    """At c07515a this log took 60 s and 3.6 GB against 5 s and 180 MB clean."""
    code = (
        "import json, resource, sys\n"
        "from fgloc.bench.fuzz_extreme import base_log, run_track, with_value\n"
        "lines = list(base_log('trackio'))\n"
        "if sys.argv[1] == 'long':\n"  # a range that w1's entry grid search sees
        "    i = next(i for i, l in enumerate(lines)\n"
        '             if b\'"a":"uav","b":"w1"\' in l and json.loads(l)[\'t\'] > 1.5)\n'
        "    lines[i] = with_value(lines[i], ('range',), 1000.0)\n"
        "o = run_track(lines, batch=False)\n"
        "assert o.untyped is None, o.untyped\n"
        "print(o.max_rss_kb)\n"
    )
    rss = {}
    for kind in ("clean", "long"):
        done = subprocess.run(
            [sys.executable, "-c", code, kind], capture_output=True, text=True, check=True
        )
        rss[kind] = int(done.stdout.split()[-1])
    assert rss["long"] <= MAX_MEMORY_RATIO * rss["clean"]


def test_bench_fuzz_extreme_small() -> None:
    report = fuzz_extreme(n_inputs=3, seed=3, batch_size=3, logs=("trackio",), time_jumps=False)
    assert report.inputs == 3 and report.estimator_runs >= 1
    assert report.untyped == 0 and report.invariant == 0 and report.invalid_json == 0
    assert report.max_memory_ratio <= MAX_MEMORY_RATIO, report.summary()
    assert report.passed


# ---------------------------------------------------------------------------------------------
# the property: extreme finite values into every record type

_TRACKIO = base_log("trackio")
_SLOTS = sorted(
    {
        (json.loads(line)["type"], path): i
        for i, line in enumerate(_TRACKIO)
        for path in numeric_paths(json.loads(line))
    }.items()
)
_FINITE = st.one_of(
    st.sampled_from(EXTREMES),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(min_value=-(2**70), max_value=2**70),
)


@settings(
    max_examples=8,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(slot=st.sampled_from(_SLOTS), value=_FINITE)
def test_extreme_finite_values_in_any_record_never_break_track(
    slot: tuple[tuple[str, tuple[str | int, ...]], int], value: float | int
) -> None:
    (_, path), i = slot
    lines = list(_TRACKIO)
    lines[i] = with_value(lines[i], path, value)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outcome = run_track(lines, batch=False)
    assert outcome.untyped is None, outcome.untyped
    assert outcome.typed is None
    assert outcome.invalid_json == 0
    assert outcome.seconds < 120.0  # generous: about 1 s
    assert (outcome.max_rss_kb - before) / 1024 < 500


# ---------------------------------------------------------------------------------------------
# other sizes that grew with a value


def test_a_gap_in_time_is_not_millions_of_empty_chunks() -> None:
    from fgloc.estimator.chunked import chunk_spans

    dense = [float(t) for t in np.arange(100.0, 225.0, 0.5)]
    assert chunk_spans(100.0, 224.5, 50.0, 10.0, dense) == chunk_spans(100.0, 224.5, 50.0, 10.0)
    times = [0.0, 1.7e9 - 5.0, 1.7e9]
    spans = chunk_spans(0.0, 1.7e9, 60.0, 20.0, times)
    assert [s.keep_from_s for s in spans] == [0.0, 60.0 * 28_333_333]  # of 28,333,334
    assert spans[-1].keep_to_s == math.inf
    assert all(any(s.keep_from_s <= t < s.keep_to_s for s in spans) for t in times)


def test_track_and_smooth_read_with_the_configs_limits(tmp_path: Path) -> None:
    """The `limits` section of `--config` is the band the command's reader applies: with
    max_range_m 5, every longer range of the log is a bad line counted by that band."""
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio, write_simulation

    log, _ = write_simulation(simulate_trackio(TrackioScenario(seed=1, duration_s=4)), tmp_path)
    cfg = tmp_path / "tight.yaml"
    cfg.write_text("limits: {max_range_m: 5.0}\n")
    ranges = [json.loads(line) for line in log.read_text().splitlines()]
    longer = sum(1 for r in ranges if r.get("type") == "range" and r["range"] > 5.0)
    assert longer > 0
    for command in ("track", "smooth"):
        out = tmp_path / command
        args = [command, str(log), "--out", str(out), "--config", str(cfg)]
        done = subprocess.run(
            [sys.executable, "-m", "fgloc", *args], capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr
        read = json.loads((out / "status.json").read_text())["read"]
        by_band = sum(n for reason, n in read["by_reason"].items() if "max_range_m" in reason)
        assert by_band == longer, (command, read["by_reason"])


def test_a_non_finite_estimate_is_counted_not_written() -> None:
    from fgloc.io.logformat import ReadReport
    from fgloc.pipeline.loop import RunSummary

    summary = RunSummary(ReadReport(source="x"))
    good = Estimate(t=1.0, id="n", xyz=(1.0, 2.0, 3.0))
    bad = Estimate(t=1.0, id="m", xyz=(math.nan, 2.0, 3.0))
    assert summary.finite([good, bad]) == [good]
    assert summary.not_finite == 1


@pytest.mark.parametrize(
    "limits",
    ["{max_sigma_m: 1.0e+300}", "{max_coord_m: 1.0e+300}", "{min_sigma_m: 10, max_sigma_m: 1}"],
)
def test_limits_widen_only_to_their_hard_caps(limits: str, tmp_path: Path) -> None:
    """A band widened past the range the estimator's arithmetic holds (the overflow and the
    indeterminate system come back), or one no value could pass, is a config error."""
    from fgloc.core.errors import ConfigError

    path = tmp_path / "limits.yaml"
    path.write_text(f"limits: {limits}\n")
    with pytest.raises(ConfigError, match="limits"):
        load_config(path)
