"""The sample log in datasets/ reads cleanly and tracks within tolerance."""

from __future__ import annotations

from pathlib import Path

from fgloc.core.config import load_config
from fgloc.core.records import Truth
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import read_log
from fgloc.pipeline.loop import run_online

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "trackio-sim"


def test_sample_log_reads_strictly_and_tracks() -> None:
    records, report = read_log(SAMPLE / "log.jsonl.gz", strict=True)
    truth_records, _ = read_log(SAMPLE / "truth.jsonl.gz", strict=True)
    truth = [r for r in truth_records if isinstance(r, Truth)]
    assert report.bad == 0 and report.late_used > 0
    summary = run_online(records, load_config(), report, keep_estimates=True)
    res = evaluate(summary.estimates, truth, (0.0, 30.0)).by_group()
    assert res["uav"].h_median < 0.6
    assert res["hop1-static"].h_median < 1.5
    assert res["hop1-static"].coverage > 0.5
