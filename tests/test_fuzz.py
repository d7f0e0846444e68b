"""The log readers are total under fuzzing: arbitrary bytes and mutated real lines give records
or counted bad lines, never an untyped exception; and the harness itself catches a reader
that is not total."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

from fgloc.bench.fuzz import (
    SAMPLE_LOG,
    TARGETS,
    Target,
    check_input,
    fuzz_log_reader,
    fuzz_readers,
    log_corpus,
    mutate,
)
from fgloc.io.logformat import ReadReport, read_log


def _problems(data: bytes) -> list[str]:
    found = []
    for name, target in TARGETS.items():
        found += [p.describe() for p in check_input(name, target, data)[1]]
    return found


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_any_bytes_give_records_or_counted_bad_lines(data: bytes) -> None:
    assert _problems(data) == []


@settings(max_examples=300, deadline=None)
@given(st.randoms(use_true_random=False))
def test_mutated_real_lines_give_records_or_counted_bad_lines(rng: random.Random) -> None:
    _, data = mutate(rng, log_corpus())
    assert _problems(data) == []


def test_a_fixed_seed_run_finds_no_untyped_exception() -> None:
    report = fuzz_log_reader(2_000, seed=11)
    assert report.inputs == 2_000 and report.bad > 0 and report.records > 0
    assert (report.untyped, report.invariant) == (0, 0), report.summary()


def _crashes_on_nan(data: bytes, strict: bool) -> ReadReport:
    if b"NaN" in data:
        raise ValueError("a reader that is not total")
    return ReadReport(lines=1, records=1)


def _loses_lines(data: bytes, strict: bool) -> ReadReport:
    return ReadReport(lines=data.count(b"\n") + 1)


def test_the_harness_reports_crashes_and_lost_lines() -> None:
    crashes = fuzz_readers({"crashes": Target(_crashes_on_nan)}, 300, seed=2)
    assert crashes.untyped > 0 and crashes.invariant == 0
    assert b"NaN" in crashes.failures[0].data
    assert "ValueError: a reader that is not total" in crashes.failures[0].detail
    loses = fuzz_readers({"loses lines": Target(_loses_lines)}, 50, seed=2)
    assert loses.untyped == 0 and loses.invariant > 0
    assert "records + bad + blank" in loses.failures[0].detail


def test_the_corpus_holds_the_sample_data_set() -> None:
    """The sample log is found where the package sits (it was lost once, silently, when the
    fuzz harness moved a folder down: `log_corpus` skips a missing file)."""
    assert SAMPLE_LOG.exists()
    assert len(log_corpus()) > len(read_log(SAMPLE_LOG)[0])
