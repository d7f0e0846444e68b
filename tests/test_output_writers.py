"""The writers beyond track and smooth follow the output-folder rules of issue 22 (`fgloc
floors`, the Locate3D network, the emulator, plan, virtual, snapshot, import): fgloc removes
or replaces only what its manifest lists, refuses a user's file at one of its output names and
an input it would overwrite (exit 2, one line), and holds the folder's lock; and the live
options and a replay's capture are checked like every other value."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from fgloc.cli import main
from fgloc.live.capture import CaptureWriter


def _main(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    monkeypatch.setattr(sys, "argv", ["fgloc", *argv])
    with pytest.raises(SystemExit) as done:
        main()
        raise SystemExit(0)
    return int(done.value.code or 0)


def _one_line_error(capsys: pytest.CaptureFixture[str], *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err
    return err


@pytest.mark.parametrize("option", ["--duration", "--until-idle"])
@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "0", "-1", "1e300", "abc"])
def test_live_durations_are_finite_seconds_above_zero(
    option: str,
    value: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["track", "loop://", "--out", str(tmp_path / "run"), option, value]
    assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, f"Invalid value for '{option}'")
    assert not (tmp_path / "run").exists()  # refused before any work


@pytest.mark.parametrize(
    ("config", "words"),
    [
        ("online: {lag_sec: 5}\n", ["online.lag_sec: unknown key", "lag_s"]),
        ("online: {lag_s: .nan}\n", ["online.lag_s"]),
        ("online: [\n", ["not valid YAML"]),
        ("- a list\n", ["not a mapping"]),
        (None, ["missing"]),
    ],
)
def test_a_replayed_capture_with_an_invalid_config_is_one_line(
    config: str | None,
    words: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    header = {"index": 0, "source": "loop://", "protocol": "jsonl", "mapping": {}}
    if config is not None:
        header["config"] = config
    capture = tmp_path / "capture.0.fgcap"
    CaptureWriter(capture, header).close()
    assert _main(["replay", str(capture), "--out", str(tmp_path / "again")], monkeypatch) == 2
    _one_line_error(capsys, str(capture), "config", *words)
