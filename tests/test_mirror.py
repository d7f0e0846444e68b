"""The `region` record of the log format: round trip and bad lines."""

from __future__ import annotations

import io
import json

import pytest

from fgloc.errors import LogFormatError
from fgloc.logformat import ReadReport, iter_records, parse_record, record_to_json, write_records
from fgloc.measurements import Region

BUILDING = ((0.0, 0.0), (50.0, 0.0), (50.0, 50.0), (0.0, 50.0))

# -- the record ------------------------------------------------------------------------------


def test_region_round_trips_in_memory() -> None:
    records = [
        Region(BUILDING, True, "building", 6.0, 9.5, ("s1", "w1")),
        Region(((0.0, -10.0), (60.0, -10.0), (60.0, -60.0), (0.0, -60.0)), False),
        Region(BUILDING, True, None, None, None, None, {"source": "floor plan"}),
    ]
    stream = io.StringIO()
    write_records(stream, records)
    report = ReadReport()
    back = list(iter_records(io.StringIO(stream.getvalue()), report, strict=True))
    assert back == records and report.bad == 0
    assert back[2].extra == {"source": "floor plan"}
    first = json.loads(stream.getvalue().splitlines()[0])
    assert first == {
        "type": "region",
        "polygon": [[0.0, 0.0], [50.0, 0.0], [50.0, 50.0], [0.0, 50.0]],
        "inside": True,
        "id": "building",
        "z_min": 6.0,
        "z_max": 9.5,
        "applies_to": ["s1", "w1"],
    }


def test_applies_to_all_is_the_same_as_absent() -> None:
    record = parse_record(
        {"type": "region", "polygon": BUILDING, "inside": True, "applies_to": "all"}
    )
    assert isinstance(record, Region) and record.applies_to is None
    assert "applies_to" not in record_to_json(record)


SQUARE = "[[0, 0], [10, 0], [10, 10], [0, 10]]"
BAD_REGIONS = [
    ('{"type": "region", "inside": true}', "missing field 'polygon'"),
    ('{"type": "region", "polygon": ' + SQUARE + "}", "missing field 'inside'"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": 1}', "true or false"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0]], "inside": true}', "3 to 256"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0], [2, 0]], "inside": true}', "no area"),
    ('{"type": "region", "polygon": [[0, 0], [4, 0], [0, 3], [3, 3]], "inside": true}',
     "self-intersecting"),
    ('{"type": "region", "polygon": [[0, 0], [1, 0, 2], [0, 1]], "inside": true}', "[x, y]"),
    ('{"type": "region", "polygon": [[0, 0], [1e9, 0], [0, 1]], "inside": true}', "beyond"),
    ('{"type": "region", "polygon": [[0, 0], ["a", 0], [0, 1]], "inside": true}', "number"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "z_min": 5, "z_max": 2}',
     "above 'z_max'"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "applies_to": []}',
     "non-empty list"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "applies_to": ["a", ""]}',
     "non-empty string"),
    ('{"type": "region", "polygon": ' + SQUARE + ', "inside": true, "id": 3}', "non-empty string"),
]  # fmt: skip


@pytest.mark.parametrize("line,reason", BAD_REGIONS)
def test_a_bad_region_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "region", "polygon": ' + SQUARE + ', "inside": true}'
    report = ReadReport()
    records = list(iter_records([good, line, good], report))
    assert len(records) == 2
    assert report.bad == 1 and report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason
    with pytest.raises(LogFormatError) as err:
        list(iter_records([good, line], ReadReport(), strict=True))
    assert err.value.line_no == 2 and reason in err.value.reason
