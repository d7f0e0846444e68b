"""`fgloc bench live`: the emulator on a pty, `fgloc track` reading it in real time at the
TrackIO testbed's 6 Hz, then `fgloc replay` of the captures; and a run where the device is
unplugged for a second. Prints the byte-to-estimate latency, whether the replay gave the same
estimates byte for byte, how soon tracking resumed after the device came back and how many
bytes sent before the unplug are missing from the capture."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgloc.bench.harness import Col, table
from fgloc.io.live.capture import EVENT, RX, read_capture


@dataclass
class LiveBenchRow:
    protocol: str
    rounds: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    replay_identical: bool
    resume_s: float | None = None
    lost_before_unplug: int | None = None


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "fgloc", *args]


def _env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parents[2])
    return dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))


def _emulate(tmp: Path, protocol: str, duration: float, extra: list[str]) -> tuple[Any, Path]:
    info = tmp / "em" / "info.json"
    args = ["emulate", "trackio", "--protocol", protocol, "--pty", "--duration", str(duration)]
    if protocol != "jsonl":
        args += ["--devices", "uav"]
    proc = subprocess.Popen(
        _cli(*args, "--info", str(info), *extra), env=_env(), stdout=subprocess.DEVNULL
    )
    while not (info.exists() and "sources" in json.loads(info.read_text())):
        if proc.poll() is not None:
            raise RuntimeError("the emulator stopped before it started")
        time.sleep(0.05)
    return proc, info


def _track(info: Path, protocol: str, out: Path, idle: float) -> dict[str, Any]:
    doc = json.loads(info.read_text())
    args = ["track", *doc["sources"], "--protocol", protocol, "--out", str(out)]
    if "mapping" in doc:
        args += ["--mapping", doc["mapping"]]
    subprocess.run(_cli(*args, "--until-idle", str(idle)), env=_env(), check=True,
                   stdout=subprocess.DEVNULL)  # fmt: skip
    return json.loads((out / "status.json").read_text())["live"]


def live_bench(
    protocol: str, duration: float, unplug: bool, log: Callable[[str], None] = print
) -> LiveBenchRow:
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        em, info = _emulate(tmp, protocol, duration, [])
        live = _track(info, protocol, tmp / "run", 1.5)
        em.wait(timeout=60)
        subprocess.run(_cli("replay", str(tmp / "run"), "--out", str(tmp / "replay")),
                       env=_env(), check=True, stdout=subprocess.DEVNULL)  # fmt: skip
        same = (tmp / "run" / "estimates.jsonl").read_bytes() == (
            tmp / "replay" / "estimates.jsonl"
        ).read_bytes()
        lat = live["latency_ms"]
        row = LiveBenchRow(protocol, lat["rounds"], lat["p50"], lat["p99"], lat["max"], same)
        log(f"{protocol}: {lat['rounds']} rounds, p99 {lat['p99']} ms, replay identical {same}")
        if unplug:
            row.resume_s, row.lost_before_unplug = _unplug_run(tmp / "u", protocol, duration)
    return row


def _unplug_run(tmp: Path, protocol: str, duration: float) -> tuple[float, int]:
    extra = ["--unplug-at", str(duration / 2), "--unplug-for", "1"]
    em, info = _emulate(tmp, protocol, duration, extra)
    live = _track(info, protocol, tmp / "run", 3.0)
    em.wait(timeout=60)
    doc = json.loads(info.read_text())
    cap = read_capture(tmp / "run" / "capture.0.fgcap")
    events = [(f.t, json.loads(f.data)) for f in cap.frames if f.kind == EVENT]
    down = next(t for t, e in events if e["link"] == "down")
    up = next(t for t, e in events if e["link"] == "up")
    got = sum(len(f.data) for f in cap.frames if f.kind == RX and f.t < down)
    resume = up - doc["unplug"]["back_wall"] + live["resume_s"][0]
    return resume, doc["unplug"]["sent_before"][0] - got


def format_live(rows: list[LiveBenchRow], duration: float) -> str:
    columns = [
        Col("protocol", 15, align="<"),
        Col("rounds", 7),
        Col("p50 ms", 8, ".1f"),
        Col("p99 ms", 8, ".1f"),
        Col("max ms", 8, ".1f"),
        Col("replay", 8),
        Col("resume s", 10, ".2f"),
        Col("lost B", 8),
    ]
    lines = [
        [
            r.protocol,
            r.rounds,
            r.p50_ms,
            r.p99_ms,
            r.max_ms,
            "same" if r.replay_identical else "DIFF",
            r.resume_s,
            r.lost_before_unplug,
        ]
        for r in rows
    ]
    return table(
        columns,
        lines,
        title=[f"emulator -> pty -> fgloc track, TrackIO testbed at 6 Hz, {duration:g} s"],
        notes=["latency: last byte of a round's measurements -> its estimates written and shown"],
        rule=False,
    )
