"""`track` and `smooth` started from a survey (`--anchors`): the file's anchors used, its
bad lines said, `--strict` and an empty file refused. Integration: `track` starts processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from fgloc.io.logformat import write_log
from fgloc.pipeline.survey import anchor_records, survey_records
from tests.helpers import one_line_error, run_main
from tests.test_survey import _atrium


def test_track_starts_from_a_survey_and_says_its_bad_lines(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _atrium()
    log = tmp_path / "log.jsonl"
    write_log(log, out.overheard)
    survey, _ = survey_records(out.overheard, sorted(out.space.anchors)[:3], heights=True)
    anchors = tmp_path / "anchors.jsonl"
    write_log(anchors, anchor_records(survey))
    with anchors.open("a") as f:
        f.write("not json\n")
    run = ["track", str(log), "--anchors", str(anchors), "--out", str(tmp_path / "run")]
    assert run_main(run, monkeypatch) == 0
    assert "1 bad lines skipped (the first at line" in capsys.readouterr().out
    assert (tmp_path / "run" / "estimates.jsonl").stat().st_size > 0
    assert run_main([*run, "--strict"], monkeypatch) == 2
    one_line_error(capsys, "anchors.jsonl:", "not valid JSON")
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert (
        run_main(
            ["smooth", str(log), "--anchors", str(empty), "--out", str(tmp_path / "s")], monkeypatch
        )
        == 2
    )
    one_line_error(capsys, "no anchor records")
