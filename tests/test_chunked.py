"""The chunked offline smoother: spans that tile the log, estimates kept once, accuracy close
to the whole-log smoother's, the same results from one process or two."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.config import EstimatorConfig
from fgloc.estimator.batch import BatchSmoother
from fgloc.estimator.chunked import ChunkedSmoother, chunk_spans
from fgloc.pipeline.loop import SYSTEMS
from tests.test_refine import ROUND_BY_ROUND, TRUE_P, _log_with_nlos_bursts


def test_spans_tile_the_log_and_overlap_on_both_sides() -> None:
    spans = chunk_spans(100.0, 225.0, 50.0, 10.0)
    assert [(s.keep_from_s, s.keep_to_s) for s in spans] == [
        (100.0, 150.0),
        (150.0, 200.0),
        (200.0, np.inf),
    ]
    assert [(s.start_s, s.end_s) for s in spans[:2]] == [(90.0, 160.0), (140.0, 210.0)]
    with pytest.raises(ValueError):
        chunk_spans(0.0, 1.0, 0.0, 1.0)


def _median_error(estimates: list) -> float:  # type: ignore[type-arg]
    late = [e for e in estimates if e.id == "tag" and e.t > 10.0]
    return float(np.median([np.linalg.norm(np.subtract(e.xyz, TRUE_P)[:2]) for e in late]))


def _chunked(workers: int) -> object:
    config = EstimatorConfig.model_validate(
        {
            "batch": {"chunk_s": 12.0, "overlap_s": 8.0, "workers": workers},
            # the tag stands still: the smoother of nodes among anchors would give it back to
            # the round-by-round smoother in every chunk after a solve of its own
            "anchored": ROUND_BY_ROUND,
        }
    )
    return ChunkedSmoother(config, plugins=SYSTEMS).smooth(_log_with_nlos_bursts())


def test_chunks_keep_each_estimate_once_and_match_the_whole_log() -> None:
    config = EstimatorConfig.model_validate({"anchored": ROUND_BY_ROUND})
    whole = BatchSmoother(config, plugins=SYSTEMS).smooth(_log_with_nlos_bursts())
    chunked = _chunked(workers=1)
    times = [e.t for e in chunked.estimates if e.id == "tag"]  # type: ignore[attr-defined]
    assert len(times) == len(set(times)) and times == sorted(times)
    assert times[-1] > 39.0
    ratio = _median_error(chunked.estimates) / _median_error(whole.estimates)  # type: ignore[attr-defined]
    assert ratio < 1.1  # measured 0.74 (0.069 vs 0.093 m)


@pytest.mark.integration  # worker processes
def test_two_worker_processes_give_the_one_process_results() -> None:
    one, two = _chunked(workers=1), _chunked(workers=2)
    assert [(e.t, e.xyz) for e in one.estimates] == [(e.t, e.xyz) for e in two.estimates]  # type: ignore[attr-defined]
