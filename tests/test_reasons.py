"""The reader's counter keys are defined once (`fgloc.core.reasons`): each is the start of
the reason of the bad line it counts, and they reach status.json as plain text."""

from __future__ import annotations

import json
from collections.abc import Sequence

import pytest

from fgloc.core.reasons import Skip, implausible, implausible_sigma, missing_field, out_of_order
from fgloc.io.logformat import MAX_LATE_S, MAX_REASON_CLASSES, ReadReport, iter_records
from fgloc.io.sources import MAX_LINE_BYTES

_RANGE = '{"type": "range", "t": 1, "a": "u", "b": "n", "range": 2.0}'
KEYED_LINES = [
    (b"\xff\n", Skip.NOT_UTF8),
    ("x" * (MAX_LINE_BYTES + 1), Skip.TOO_LONG),
    ("not json", Skip.NOT_JSON),
    ("[" * 100_000, Skip.NOT_JSON),
    ("[1, 2, 3]", Skip.NOT_OBJECT),
    ('{"t": 1}', Skip.NO_TYPE),
    (_RANGE.replace('"n"', '"u"'), Skip.SAME_NODE),
    ('{"type": "odometry", "t0": 2, "t": 1, "id": "n", "delta": [0, 0, 0]}',
     Skip.ODOMETRY_BACKWARDS),
    (_RANGE.replace(', "b": "n"', ""), missing_field("range", "b")),
    (_RANGE.replace("2.0", "2e6"), implausible("range", "range", "max_range_m")),
    (_RANGE.replace("}", ', "sigma": 1e-9}'), implausible_sigma("range", "sigma", "sigma_m")),
]  # fmt: skip


def _report(lines: Sequence[bytes | str]) -> ReadReport:
    report = ReadReport()
    list(iter_records(lines, report))
    return report


@pytest.mark.parametrize(("line", "key"), KEYED_LINES)
def test_a_bad_line_is_counted_under_its_key(line: bytes | str, key: str) -> None:
    report = _report([line])
    assert report.by_reason == {key: 1}
    assert report.first_bad[0].reason.startswith(key)


def test_the_keys_of_the_default_bounds() -> None:
    assert out_of_order(MAX_LATE_S) == Skip.OUT_OF_ORDER
    assert f"line longer than {MAX_LINE_BYTES} bytes" == Skip.TOO_LONG


def test_time_order_keys() -> None:
    lines = [_RANGE.replace('"t": 1', f'"t": {t}') for t in (100, 101, 10_000, 102, 103, 104, 50)]
    assert _report(lines).by_reason == {Skip.OUT_OF_ORDER: 1, Skip.FROM_FUTURE: 1}


def test_keys_beyond_the_classes_kept_are_other_reasons() -> None:
    lines = [f'{{"type": "warp{i}"}}' for i in range(MAX_REASON_CLASSES + 2)]
    report = _report(lines)
    assert len(report.by_reason) == MAX_REASON_CLASSES + 1 and report.by_reason[Skip.OTHER] == 2


def test_status_json_holds_the_prose() -> None:
    report = _report(["not json", "[1]"])
    assert json.loads(json.dumps(dict(report.by_reason))) == {
        "not valid JSON": 1,
        "line is not a JSON object": 1,
    }
