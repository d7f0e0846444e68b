"""Signals in a running `fgloc smooth` / `fgloc track` (real child processes): Ctrl-C twice
then SIGTERM, 20 ms apart, once the run is under way. Every output stays valid to its last
complete record, the estimates computed so far are written, and the exit code is 128 + the
first signal. The handler itself (`fgloc.core.stops`) in process: the first signal raises, later
ones are counted, and a held block raises the first one when it ends."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fgloc.core import stops
from fgloc.core.errors import Interrupted
from fgloc.io.logformat import write_log
from tests.helpers import simulated_testbed

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="POSIX signals")


def _start(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, "-m", "fgloc", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_until(proc: subprocess.Popen[str], ready: Callable[[], bool]) -> None:
    """Until the run shows it is under way (no sleep-then-signal)."""
    deadline = time.monotonic() + 120
    while not ready():
        assert proc.poll() is None, f"the run ended before it was signalled: {proc.stderr}"
        assert time.monotonic() < deadline, "the run never got under way"
        time.sleep(0.02)


def _signal_three_times(proc: subprocess.Popen[str]) -> tuple[str, str]:
    for signum in (signal.SIGINT, signal.SIGINT, signal.SIGTERM):
        proc.send_signal(signum)
        time.sleep(0.02)  # 20 ms apart, as a user's Ctrl-C, Ctrl-C, kill
    return proc.communicate(timeout=120)


def _status(out: Path) -> dict[str, object] | None:
    try:
        return json.loads((out / "status.json").read_text())
    except FileNotFoundError:
        return None


def _assert_outputs_valid(out: Path, state: str = "interrupted") -> int:
    """Every file parses to its last line; returns the number of estimates."""
    lines = (out / "estimates.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    assert all(r["type"] == "estimate" for r in rows)
    for tum in (out / "tum").glob("*.tum"):
        text = tum.read_text()
        assert text.endswith("\n")
        assert all(len(row.split()) == 8 for row in text.splitlines())
    status = _status(out)
    assert status is not None and status["run"]["state"] == state  # type: ignore[index]
    assert status["run"]["estimates"] == len(rows)  # type: ignore[index]
    return len(rows)


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("signals") / "log.jsonl"
    write_log(path, simulated_testbed(seed=2, duration_s=16.0).records)
    return path


def test_smooth_signalled_three_times_writes_the_estimates_so_far(
    log: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    proc = _start("smooth", str(log), "--out", str(out), "--no-progress")

    def smoothing() -> bool:  # a checkpoint shows nodes in the smoother's graph
        status = _status(out)
        nodes = status["nodes"] if status is not None else []
        return any(n["state"] == "tracking" for n in nodes)  # type: ignore[attr-defined]

    _wait_until(proc, smoothing)
    _, stderr = _signal_three_times(proc)
    assert proc.returncode == 128 + signal.SIGINT, stderr
    assert "Traceback" not in stderr
    assert _assert_outputs_valid(out) > 0


def test_track_signalled_three_times_keeps_every_file_whole(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start("track", str(log), "--out", str(out))
    estimates = out / "estimates.jsonl"
    _wait_until(proc, lambda: estimates.exists() and estimates.stat().st_size > 0)
    _, stderr = _signal_three_times(proc)
    assert proc.returncode == 128 + signal.SIGINT, stderr
    assert "Traceback" not in stderr
    assert _assert_outputs_valid(out) > 0


def test_a_signal_after_the_run_has_ended_is_no_traceback_and_no_kill(tmp_path: Path) -> None:
    """Ctrl-C as `track` prints its last line (its outputs are written): the command exits 0,
    or 130 if main was still returning, never killed by the signal (-2) or with an
    "Exception ignored" traceback from Python's shutdown. Two runs to their end: of a short
    log (the moment after the end is the one that matters)."""
    log = tmp_path / "short.jsonl"
    write_log(log, simulated_testbed(seed=2, duration_s=6.0).records)
    for attempt in range(2):
        out = tmp_path / f"run{attempt}"
        proc = _start("track", str(log), "--out", str(out))
        assert proc.stdout is not None
        for line in proc.stdout:
            if "estimates ->" in line:  # the last line: the run is done
                break
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode in (0, 128 + signal.SIGINT), stderr
        assert "Traceback" not in stderr and "Exception ignored" not in stderr
        assert _assert_outputs_valid(out, state="finished") > 0


def test_sigterm_first_is_exit_code_143(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start("track", str(log), "--out", str(out))
    estimates = out / "estimates.jsonl"
    _wait_until(proc, lambda: estimates.exists() and estimates.stat().st_size > 0)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped by SIGTERM" in stderr
    _assert_outputs_valid(out)


def test_the_first_signal_raises_and_later_ones_are_only_noted() -> None:
    stops.reset()
    try:
        with pytest.raises(Interrupted) as first:
            stops.on_signal(signal.SIGTERM, None)
        assert first.value.exit_code == 143
        stops.on_signal(signal.SIGINT, None)  # noted: the flush goes on
        stops.on_signal(signal.SIGINT, None)
        assert stops.requested() == signal.SIGTERM
    finally:
        stops.reset()


def test_a_held_block_finishes_then_raises_the_first_signal() -> None:
    stops.reset()
    done = []
    try:
        with pytest.raises(Interrupted) as stop, stops.held():
            stops.on_signal(signal.SIGINT, None)
            stops.on_signal(signal.SIGTERM, None)
            done.append("flushed")
        assert done == ["flushed"] and stop.value.exit_code == 130
    finally:
        stops.reset()
