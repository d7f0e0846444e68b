"""The live end-to-end tests' ways to run fgloc: `fgloc emulate` playing a short TrackIO
scenario as devices, `fgloc track` reading them, and the estimates' errors against the
emulated truth (`test_live_e2e`, `test_live_devices`)."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fgloc.core.records import Estimate, Truth
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import read_log

ROOT = Path(__file__).resolve().parents[1]


def env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def fgloc(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fgloc", *args],
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def info(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())  # type: ignore[no-any-return]


@contextmanager
def emulator(tmp: Path, *args: str, finish: bool = True) -> Iterator[Path]:
    path = tmp / "em" / "info.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fgloc", "emulate", "trackio", "--info", str(path), *args],
        env=env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while not (path.exists() and "sources" in info(path)):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the emulator did not start"
            time.sleep(0.05)
        yield path
        if finish:
            proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def truth(info_path: Path, host_clock: bool) -> list[Truth]:
    doc = info(info_path)
    shift = doc["t0_wall"] - doc["t_first"] if host_clock else 0.0
    records, _ = read_log(info_path.parent / "truth.jsonl")
    return [dataclasses.replace(r, t=r.t + shift) for r in records if isinstance(r, Truth)]


def errors(run: Path, truth: list[Truth]) -> dict[str, float]:
    records, _ = read_log(run / "estimates.jsonl")
    ests = [r for r in records if isinstance(r, Estimate)]
    return {c.group: c.h_median for c in evaluate(ests, truth, None).classes if c.estimates}


def track(*args: str) -> subprocess.CompletedProcess[str]:
    return fgloc("track", *args)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
