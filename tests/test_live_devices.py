"""End to end through real pseudo-terminals and loopback TCP, the devices' own protocols:
`fgloc emulate` plays a short TrackIO scenario as DWM1001 devices (shell, TLV), `fgloc track`
reads them with a mapping; one port unplugged; a bad port, mapping or protocol is one line
and exit code 2 or a report. The JSON-lines runs: `test_live_e2e`."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from fgloc.core.records import Range
from fgloc.io.live.capture import read_capture
from fgloc.io.logformat import read_log
from tests import emulated

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys and termios: Linux")


def test_dwm1001_shell_through_a_pty_with_the_mapping(tmp_path: Path) -> None:
    args = ("--protocol", "dwm1001-shell", "--pty", "--duration", "6", "--devices", "uav")
    with emulated.emulator(tmp_path, *args) as info:
        doc = emulated.info(info)
        run = emulated.track(
            *doc["sources"],
            "--protocol", "dwm1001-shell",
            "--mapping", doc["mapping"],
            "--out", str(tmp_path / "run"),
            "--until-idle", "1.5",
        )  # fmt: skip
    assert run.returncode == 0, run.stderr
    records, _ = read_log(tmp_path / "run" / "log.jsonl")
    ends = {r.b for r in records if isinstance(r, Range)}
    assert {"beacon1", "beacon2", "beacon3", "beacon4", "s1"} <= ends
    errors = emulated.errors(tmp_path / "run", emulated.truth(info, host_clock=True))
    assert errors["uav"] < 2.0, errors


def test_one_port_unplugged_the_others_keep_tracking(tmp_path: Path) -> None:
    args = ("--protocol", "dwm1001-shell", "--pty", "--duration", "7", "--devices", "uav,s2")
    unplug = ("--unplug-at", "2.5", "--unplug-for", "1.5", "--unplug-devices", "s2")
    with emulated.emulator(tmp_path, *args, *unplug) as info:
        doc = emulated.info(info)
        run = emulated.track(
            *doc["sources"],
            "--protocol", "dwm1001-shell",
            "--mapping", doc["mapping"],
            "--out", str(tmp_path / "run"),
            "--until-idle", "2.5",
        )  # fmt: skip
    assert run.returncode == 0, run.stderr
    doc = emulated.info(info)
    live = json.loads((tmp_path / "run" / "status.json").read_text())["live"]
    by_name = {Path(s["source"]).name: s for s in live["sources"]}
    assert by_name["dev-s2"]["reconnects"] == 1 and by_name["dev-uav"]["reconnects"] == 0
    records, _ = read_log(tmp_path / "run" / "log.jsonl")
    down, back = doc["unplug"]["down_wall"], doc["unplug"]["back_wall"]
    uav_in_gap = [r for r in records if isinstance(r, Range) and r.a == "uav" and down < r.t < back]
    s2_in_gap = [r for r in records if isinstance(r, Range) and r.a == "s2" and down < r.t < back]
    assert len(uav_in_gap) > 20 and not s2_in_gap  # the UAV's port went on, 6 rounds a second
    assert any(isinstance(r, Range) and r.a == "s2" and r.t > back for r in records)


def test_dwm1001_tlv_over_tcp_polls_and_tracks(tmp_path: Path) -> None:
    port = emulated.free_port()
    args = ("--protocol", "dwm1001-tlv", "--tcp", f"127.0.0.1:{port}", "--duration", "6")
    with emulated.emulator(tmp_path, *args, "--devices", "uav") as info:
        doc = emulated.info(info)
        assert doc["sources"] == [f"socket://127.0.0.1:{port}"]
        run = emulated.track(
            *doc["sources"],
            "--protocol", "dwm1001-tlv",
            "--mapping", doc["mapping"],
            "--out", str(tmp_path / "run"),
            "--until-idle", "1.5",
            "--rerun", "save",
        )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "run" / "recording.rrd").stat().st_size > 10_000  # streamed to Rerun
    cap = read_capture(tmp_path / "run" / "capture.0.fgcap")
    assert any(f.data == b"\x0c\x00" for f in cap.frames)  # the polls are captured too
    errors = emulated.errors(tmp_path / "run", emulated.truth(info, host_clock=True))
    assert errors["uav"] < 2.0, errors


def test_a_missing_or_busy_port_is_one_line_and_exit_code_2(tmp_path: Path) -> None:
    missing = emulated.track("/dev/ttyFGLOC-none", "--out", str(tmp_path / "a"))
    assert missing.returncode == 2
    assert missing.stderr.count("\n") == 1 and "/dev/ttyFGLOC-none" in missing.stderr
    import serial

    master, slave = os.openpty()
    path = os.ttyname(slave)
    holder = serial.Serial(path, 115200, exclusive=True)
    try:
        busy = emulated.track(path, "--out", str(tmp_path / "b"))
    finally:
        holder.close()
        os.close(master)
        os.close(slave)
    assert busy.returncode == 2 and "busy" in busy.stderr, busy.stderr
    refused = emulated.track(
        f"socket://127.0.0.1:{emulated.free_port()}", "--out", str(tmp_path / "c")
    )
    assert refused.returncode == 2


def test_a_mapping_naming_an_unknown_device_stops_before_anything_starts(tmp_path: Path) -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    mapping = tmp_path / "map.yaml"
    mapping.write_text(f"devices:\n  C0A1: {{node: uav}}\nsources:\n  {path}: BEEF\n")
    try:
        run = emulated.track(path, "--protocol", "dwm1001-shell", "--mapping", str(mapping),
                             "--out", str(tmp_path / "run"))  # fmt: skip
    finally:
        os.close(master)
        os.close(slave)
    assert run.returncode == 2 and "BEEF" in run.stderr
    assert not (tmp_path / "run").exists()


def test_a_device_speaking_another_protocol_is_reported(tmp_path: Path) -> None:
    with emulated.emulator(tmp_path, "--protocol", "jsonl", "--pty", "--duration", "3") as info:
        (source,) = emulated.info(info)["sources"]
        mapping = tmp_path / "map.yaml"
        mapping.write_text(f"devices:\n  C0A1: {{node: uav}}\nsources:\n  {source}: C0A1\n")
        run = emulated.track(source, "--protocol", "dwm1001-shell", "--mapping", str(mapping),
                             "--out", str(tmp_path / "run"), "--until-idle", "1.5")  # fmt: skip
    assert "speaks jsonl, not dwm1001-shell" in run.stdout + run.stderr, run.stderr
    status = json.loads((tmp_path / "run" / "status.json").read_text())["live"]
    assert any("jsonl" in p for p in status["problems"])
