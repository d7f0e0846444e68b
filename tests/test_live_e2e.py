"""End to end through real pseudo-terminals: `fgloc emulate` plays a short TrackIO scenario
as JSON-lines devices, `fgloc track` reads them, and the estimates are compared with the
truth; the captures replay to the same estimates; an unplugged device comes back; a killed or
stopped run leaves readable outputs. The other protocols, TCP and bad ports or mappings:
`test_live_devices` (apart, the two files run on two workers)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fgloc.io.live.capture import EVENT, RX, read_capture
from tests import emulated

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys and termios: Linux")


def test_jsonl_through_a_pty_tracks_the_truth_and_replays_bit_for_bit(tmp_path: Path) -> None:
    with emulated.emulator(tmp_path, "--protocol", "jsonl", "--pty", "--duration", "9") as info:
        (source,) = emulated.info(info)["sources"]
        run = emulated.track(source, "--out", str(tmp_path / "run"), "--until-idle", "1.5")
    assert run.returncode == 0, run.stderr
    assert "byte-to-estimate latency" in run.stdout
    errors = emulated.errors(tmp_path / "run", emulated.truth(info, host_clock=False))
    assert errors["uav"] < 1.5 and errors["hop1-static"] < 3.0, errors
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["live"]["latency_ms"]["rounds"] > 20
    assert status["live"]["sources"][0]["rx_bytes"] == sum(emulated.info(info)["sent_bytes"])
    replay = emulated.fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    live = (tmp_path / "run" / "estimates.jsonl").read_bytes()
    assert live and live == (tmp_path / "replay" / "estimates.jsonl").read_bytes()
    assert (tmp_path / "run" / "log.jsonl").read_bytes() == (
        tmp_path / "replay" / "log.jsonl"
    ).read_bytes()


def test_an_unplugged_device_comes_back_and_nothing_received_is_lost(tmp_path: Path) -> None:
    args = ("--protocol", "jsonl", "--pty", "--duration", "8", "--unplug-at", "3")
    with emulated.emulator(tmp_path, *args, "--unplug-for", "1", "--noise", "0.03") as info:
        (source,) = emulated.info(info)["sources"]
        run = emulated.track(source, "--out", str(tmp_path / "run"), "--until-idle", "3")
    assert run.returncode == 0, run.stderr
    doc = emulated.info(info)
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
    with emulated.emulator(tmp_path, *args, finish=False) as info:
        (source,) = emulated.info(info)["sources"]
        track = subprocess.Popen(
            [sys.executable, "-m", "fgloc", "track", source, "--out", str(tmp_path / "run")],
            env=emulated.env(),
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
    replay = emulated.fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    evaluated = emulated.fgloc("eval", str(estimates), str(info.parent / "truth.jsonl"))
    assert evaluated.returncode == 0 and "uav" in evaluated.stdout
    live = estimates.read_bytes()
    whole = live[: live.rfind(b"\n") + 1]
    assert whole and (tmp_path / "replay" / "estimates.jsonl").read_bytes().startswith(whole)


def test_a_live_run_stopped_by_ctrl_c_solves_what_it_received_as_its_replay(
    tmp_path: Path,
) -> None:
    """Ctrl-C (twice, then SIGTERM) mid-run: the links stop, every frame they captured is
    still cut and solved, so the replay of the captures gives the same estimates."""
    with emulated.emulator(
        tmp_path, "--protocol", "jsonl", "--pty", "--duration", "8", finish=False
    ) as info:
        (source,) = emulated.info(info)["sources"]
        track = subprocess.Popen(
            [sys.executable, "-m", "fgloc", "track", source, "--out", str(tmp_path / "run")],
            env=emulated.env(),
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
    replay = emulated.fgloc("replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stderr
    live = estimates.read_bytes()
    assert live and live == (tmp_path / "replay" / "estimates.jsonl").read_bytes()
