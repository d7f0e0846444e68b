"""End to end through real pseudo-terminals and loopback TCP: `fgloc emulate` plays a short
TrackIO scenario as devices, `fgloc track` reads them, and the estimates are compared with
the truth; the captures replay to the same estimates; an unplugged device comes back; a
killed run leaves readable outputs; a bad port or mapping is one line and exit code 2."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from fgloc.core.records import Estimate, Range, Truth
from fgloc.eval.metrics import evaluate
from fgloc.io.live.capture import EVENT, RX, read_capture
from fgloc.io.logformat import read_log

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys and termios: Linux")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _fgloc(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fgloc", *args],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _info(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())  # type: ignore[no-any-return]


@contextmanager
def _emulator(tmp: Path, *args: str, finish: bool = True) -> Iterator[Path]:
    info = tmp / "em" / "info.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fgloc", "emulate", "trackio", "--info", str(info), *args],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while not (info.exists() and "sources" in _info(info)):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the emulator did not start"
            time.sleep(0.05)
        yield info
        if finish:
            proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _truth(info_path: Path, host_clock: bool) -> list[Truth]:
    info = _info(info_path)
    shift = info["t0_wall"] - info["t_first"] if host_clock else 0.0
    records, _ = read_log(info_path.parent / "truth.jsonl")
    return [dataclasses.replace(r, t=r.t + shift) for r in records if isinstance(r, Truth)]


def _errors(run: Path, truth: list[Truth]) -> dict[str, float]:
    records, _ = read_log(run / "estimates.jsonl")
    ests = [r for r in records if isinstance(r, Estimate)]
    return {c.group: c.h_median for c in evaluate(ests, truth, None).classes if c.estimates}


def _track(*args: str) -> subprocess.CompletedProcess[str]:
    return _fgloc("track", *args)


def test_jsonl_through_a_pty_tracks_the_truth_and_replays_bit_for_bit(tmp_path: Path) -> None:
    with _emulator(tmp_path, "--protocol", "jsonl", "--pty", "--duration", "9") as info:
        (source,) = _info(info)["sources"]
        run = _track(source, "--out", str(tmp_path / "run"), "--until-idle", "1.5")
    assert run.returncode == 0, run.stderr
    assert "byte-to-estimate latency" in run.stdout
    errors = _errors(tmp_path / "run", _truth(info, host_clock=False))
    assert errors["uav"] < 1.5 and errors["hop1-static"] < 3.0, errors
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["live"]["latency_ms"]["rounds"] > 20
    assert status["live"]["sources"][0]["rx_bytes"] == sum(_info(info)["sent_bytes"])
    replay = _fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    live = (tmp_path / "run" / "estimates.jsonl").read_bytes()
    assert live and live == (tmp_path / "replay" / "estimates.jsonl").read_bytes()
    assert (tmp_path / "run" / "log.jsonl").read_bytes() == (
        tmp_path / "replay" / "log.jsonl"
    ).read_bytes()


def test_dwm1001_shell_through_a_pty_with_the_mapping(tmp_path: Path) -> None:
    args = ("--protocol", "dwm1001-shell", "--pty", "--duration", "6", "--devices", "uav")
    with _emulator(tmp_path, *args) as info:
        doc = _info(info)
        run = _track(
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
    errors = _errors(tmp_path / "run", _truth(info, host_clock=True))
    assert errors["uav"] < 2.0, errors


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_one_port_unplugged_the_others_keep_tracking(tmp_path: Path) -> None:
    args = ("--protocol", "dwm1001-shell", "--pty", "--duration", "7", "--devices", "uav,s2")
    unplug = ("--unplug-at", "2.5", "--unplug-for", "1.5", "--unplug-devices", "s2")
    with _emulator(tmp_path, *args, *unplug) as info:
        doc = _info(info)
        run = _track(
            *doc["sources"],
            "--protocol", "dwm1001-shell",
            "--mapping", doc["mapping"],
            "--out", str(tmp_path / "run"),
            "--until-idle", "2.5",
        )  # fmt: skip
    assert run.returncode == 0, run.stderr
    doc = _info(info)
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
    port = _free_port()
    args = ("--protocol", "dwm1001-tlv", "--tcp", f"127.0.0.1:{port}", "--duration", "6")
    with _emulator(tmp_path, *args, "--devices", "uav") as info:
        doc = _info(info)
        assert doc["sources"] == [f"socket://127.0.0.1:{port}"]
        run = _track(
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
    errors = _errors(tmp_path / "run", _truth(info, host_clock=True))
    assert errors["uav"] < 2.0, errors


def test_an_unplugged_device_comes_back_and_nothing_received_is_lost(tmp_path: Path) -> None:
    args = ("--protocol", "jsonl", "--pty", "--duration", "8", "--unplug-at", "3")
    with _emulator(tmp_path, *args, "--unplug-for", "1", "--noise", "0.03") as info:
        (source,) = _info(info)["sources"]
        run = _track(source, "--out", str(tmp_path / "run"), "--until-idle", "3")
    assert run.returncode == 0, run.stderr
    doc = _info(info)
    cap = read_capture(tmp_path / "run" / "capture.0.fgcap")
    events = [(f.t, json.loads(f.data)) for f in cap.frames if f.kind == EVENT]
    down_t = next(t for t, e in events if e["link"] == "down")
    up_t = next(t for t, e in events if e["link"] == "up")
    before = b"".join(f.data for f in cap.frames if f.kind == RX and f.t < down_t)
    assert len(before) == doc["unplug"]["sent_before"][0]
    status = json.loads((tmp_path / "run" / "status.json").read_text())["live"]
    assert status["sources"][0]["reconnects"] == 1
    assert status["sources"][0]["parser"]["bad_frames"] > 0  # the noisy lines, counted
    assert status["sources"][0]["rx_bytes"] == sum(doc["sent_bytes"])
    resumed = up_t - doc["unplug"]["back_wall"] + status["resume_s"][0]
    assert 0 <= resumed < 2.0
    assert "tracking resumed" in run.stdout


def test_a_killed_run_leaves_outputs_that_replay_and_eval_read(tmp_path: Path) -> None:
    args = ("--protocol", "jsonl", "--pty", "--duration", "8")
    with _emulator(tmp_path, *args, finish=False) as info:
        (source,) = _info(info)["sources"]
        track = subprocess.Popen(
            [sys.executable, "-m", "fgloc", "track", source, "--out", str(tmp_path / "run")],
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        estimates = tmp_path / "run" / "estimates.jsonl"
        deadline = time.monotonic() + 60
        while not (estimates.exists() and estimates.stat().st_size > 20_000):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(track.pid, signal.SIGKILL)
        track.wait()
    replay = _fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    evaluated = _fgloc("eval", str(estimates), str(info.parent / "truth.jsonl"))
    assert evaluated.returncode == 0 and "uav" in evaluated.stdout
    live = estimates.read_bytes()
    whole = live[: live.rfind(b"\n") + 1]
    assert whole and (tmp_path / "replay" / "estimates.jsonl").read_bytes().startswith(whole)


def test_a_missing_or_busy_port_is_one_line_and_exit_code_2(tmp_path: Path) -> None:
    missing = _track("/dev/ttyFGLOC-none", "--out", str(tmp_path / "a"))
    assert missing.returncode == 2
    assert missing.stderr.count("\n") == 1 and "/dev/ttyFGLOC-none" in missing.stderr
    import serial

    master, slave = os.openpty()
    path = os.ttyname(slave)
    holder = serial.Serial(path, 115200, exclusive=True)
    try:
        busy = _track(path, "--out", str(tmp_path / "b"))
    finally:
        holder.close()
        os.close(master)
        os.close(slave)
    assert busy.returncode == 2 and "busy" in busy.stderr, busy.stderr
    refused = _track(f"socket://127.0.0.1:{_free_port()}", "--out", str(tmp_path / "c"))
    assert refused.returncode == 2


def test_a_mapping_naming_an_unknown_device_stops_before_anything_starts(tmp_path: Path) -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    mapping = tmp_path / "map.yaml"
    mapping.write_text(f"devices:\n  C0A1: {{node: uav}}\nsources:\n  {path}: BEEF\n")
    try:
        run = _track(path, "--protocol", "dwm1001-shell", "--mapping", str(mapping), "--out",
                     str(tmp_path / "run"))  # fmt: skip
    finally:
        os.close(master)
        os.close(slave)
    assert run.returncode == 2 and "BEEF" in run.stderr
    assert not (tmp_path / "run").exists()


def test_a_device_speaking_another_protocol_is_reported(tmp_path: Path) -> None:
    with _emulator(tmp_path, "--protocol", "jsonl", "--pty", "--duration", "3") as info:
        (source,) = _info(info)["sources"]
        mapping = tmp_path / "map.yaml"
        mapping.write_text(f"devices:\n  C0A1: {{node: uav}}\nsources:\n  {source}: C0A1\n")
        run = _track(source, "--protocol", "dwm1001-shell", "--mapping", str(mapping),
                     "--out", str(tmp_path / "run"), "--until-idle", "1.5")  # fmt: skip
    assert "speaks jsonl, not dwm1001-shell" in run.stdout + run.stderr, run.stderr
    status = json.loads((tmp_path / "run" / "status.json").read_text())["live"]
    assert any("jsonl" in p for p in status["problems"])


def test_a_live_run_stopped_by_ctrl_c_solves_what_it_received_as_its_replay(
    tmp_path: Path,
) -> None:
    """Ctrl-C (twice, then SIGTERM) mid-run: the links stop, every frame they captured is
    still cut and solved, so the replay of the captures gives the same estimates."""
    with _emulator(
        tmp_path, "--protocol", "jsonl", "--pty", "--duration", "8", finish=False
    ) as info:
        (source,) = _info(info)["sources"]
        track = subprocess.Popen(
            [sys.executable, "-m", "fgloc", "track", source, "--out", str(tmp_path / "run")],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        estimates = tmp_path / "run" / "estimates.jsonl"
        deadline = time.monotonic() + 60
        while not (estimates.exists() and estimates.stat().st_size > 5_000):
            assert track.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM):
            track.send_signal(sig)
            time.sleep(0.02)
        _, err = track.communicate(timeout=60)
    assert track.returncode == 130, err
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["run"]["state"] == "interrupted"
    replay = _fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    live = estimates.read_bytes()
    assert live and live == (tmp_path / "replay" / "estimates.jsonl").read_bytes()
