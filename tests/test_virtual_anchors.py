"""Virtual anchors (Locate3D §3.2): the `camera_track` record, registration of unlabelled
camera tracks to nodes by trajectory correlation, the fixes it yields, and the CLI."""

from __future__ import annotations

import io

import pytest

from fgloc.errors import LogFormatError
from fgloc.logformat import ReadReport, iter_records, parse_record, record_to_json, write_records
from fgloc.measurements import CameraTrack

# ---------------------------------------------------------------------------------------------
# the record


def test_camera_track_round_trips_in_memory() -> None:
    records = [
        CameraTrack(1.0, "cam1", "17", (4.2, 3.1, 1.7), 0.08),
        CameraTrack(1.1, "cam2", "3", (4.3, 3.0, 1.7), None, {"person": "p1"}),
    ]
    stream = io.StringIO()
    write_records(stream, records)
    back = list(iter_records(stream.getvalue().splitlines(), ReadReport()))
    assert back == records
    assert [r.extra for r in back] == [{}, {"person": "p1"}]
    assert record_to_json(records[0])["type"] == "camera_track"


BAD_CAMERA_TRACKS = [
    ('{"type": "camera_track", "t": 1, "camera": "c", "xyz": [1, 2, 3]}', "missing field 'track'"),
    ('{"type": "camera_track", "t": 1, "camera": "", "track": "1", "xyz": [1, 2, 3]}',
     "non-empty string"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": 4, "xyz": [1, 2, 3]}',
     "non-empty string"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2]}',
     "3 numbers"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2, 3], '
     '"sigma": 0}', "> 0"),
]  # fmt: skip


@pytest.mark.parametrize("line,reason", BAD_CAMERA_TRACKS)
def test_a_bad_camera_track_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2, 3]}'
    report = ReadReport()
    records = list(iter_records([good, line, good], report))
    assert len(records) == 2
    assert report.bad == 1 and report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason
    with pytest.raises(LogFormatError) as err:
        list(iter_records([good, line], ReadReport(), strict=True))
    assert err.value.line_no == 2 and reason in err.value.reason


def test_a_camera_track_names_no_node() -> None:
    record = parse_record(
        {"type": "camera_track", "t": 2.0, "camera": "c", "track": "9", "xyz": [0, 0, 1.7]}
    )
    assert isinstance(record, CameraTrack) and record.sigma is None
    assert not hasattr(record, "id")
