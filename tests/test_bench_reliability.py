"""The reliability benches: their tables compute what they print, and each runs end to end."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.bench.reliability import (
    GrossOutlierScenario,
    MemoryBench,
    MemoryRun,
    OutlierBench,
    OutlierRow,
    format_memory,
    format_outliers,
    memory_bench,
    outlier_bench,
)
from fgloc.bench.trackio import seed_range
from fgloc.core.config import load_config
from fgloc.core.errors import ConfigError
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport
from fgloc.pipeline.loop import run_online
from fgloc.sim.trackio import simulate_trackio


def test_memory_table_prints_the_ratio_and_verdict() -> None:
    ok = MemoryBench(MemoryRun(600.0, 200.0, 1.0, 2.0), MemoryRun(7200.0, 210.0, 3.0, 4.0))
    grown = MemoryBench(ok.short, MemoryRun(7200.0, 300.0, 3.0, 4.0))
    assert "ratio long/short 1.050 (target <= 1.10): ok" in format_memory(ok)
    assert "ratio long/short 1.500 (target <= 1.10): ABOVE TARGET" in format_memory(grown)
    assert "   120 m         300.0" in format_memory(grown)


def test_outlier_table_prints_the_ratios() -> None:
    row = OutlierRow("static", 0.10, 0.15, 0.08, 0.04, 0.93)
    table = format_outliers(OutlierBench([row], [1, 3], 60.0, "typical", 0.05, (3.0, 20.0)))
    line = next(ln for ln in table.splitlines() if ln.startswith("static"))
    assert line.split() == ["static", "0.100", "0.150", "1.50", "0.080", "0.040", "0.50", "93.0%"]
    assert "5 % outliers of +3..20 m" in table


def test_gross_outlier_scenario_overrides_the_range_and_the_simulator_uses_it() -> None:
    sc = GrossOutlierScenario(
        duration_s=5.0, outlier_prob=1.0, outlier_min_m=3.0, outlier_max_m=4.0
    )
    profile = sc.radio_profile()
    assert (profile.outlier_prob, profile.outlier_min_m, profile.outlier_max_m) == (1.0, 3.0, 4.0)
    excess = np.array([lab.outlier_m for lab in simulate_trackio(sc).labels])
    hit = excess[excess > 0]  # the UAV-beacon links get half the share
    assert len(hit) > len(excess) / 2 and hit.min() >= 3.0 and hit.max() <= 4.0


@pytest.mark.integration  # child processes
def test_memory_bench_measures_each_child(tmp_path) -> None:  # type: ignore[no-untyped-def]
    result = memory_bench((3.0, 6.0), seed=2, work_dir=tmp_path, log=lambda _: None)
    assert [r.duration_s for r in (result.short, result.long)] == [3.0, 6.0]
    for run in (result.short, result.long):
        assert 30.0 < run.peak_rss_mib < 4096.0  # a Python with gtsam, not the bare launcher
        assert run.track_s > 0 and run.sim_s > 0
    assert list(tmp_path.iterdir()) == []  # the logs were temporary


def test_outlier_bench_rows_are_the_medians_of_the_runs() -> None:
    """A row per class present, and its clean online median is the one `fgloc track`'s
    pipeline gives on the same scenario, computed here apart from the bench's pooling."""
    config = load_config(None)
    result = outlier_bench([1], 10.0, config, log=lambda _: None)
    assert {r.cls for r in result.rows} >= {"static", "walking", "uav"}
    for r in result.rows:
        assert np.isfinite([r.online_clean, r.online_outliers, r.batch_clean]).all()
    sc = GrossOutlierScenario(seed=1, duration_s=10.0)
    sim = simulate_trackio(sc)
    run = run_online(sim.records, config, ReadReport(), keep_estimates=True)
    errors = evaluate(run.estimates, sim.truth, (sc.t0_s, sc.t0_s + 10.0)).errors_h
    row = {r.cls: r for r in result.rows}
    assert row["static"].online_clean == float(np.median(errors["hop1-static"]))
    assert row["uav"].online_clean == float(np.median(errors["uav"]))
    assert row["static"].online_ratio != 1.0  # the outlier run is another run


def test_outlier_bench_rejects_an_unknown_radio() -> None:
    with pytest.raises(ConfigError, match="unknown radio profile"):
        outlier_bench([1], 10.0, load_config(None), radio="loud")


def test_seed_range() -> None:
    assert seed_range("1-3") == [1, 2, 3]
    assert seed_range("4") == [4]


def test_cli_bench_outliers_names_a_bad_radio() -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    result = CliRunner().invoke(app, ["bench", "outliers", "--radio", "loud", "--seeds", "1"])
    assert result.exit_code == 2  # a usage error, before any work
    assert "Invalid value for '--radio'" in result.output and "'loud'" in result.output
