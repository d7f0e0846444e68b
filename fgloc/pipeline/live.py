"""`fgloc track SOURCE... --protocol P` on live links, and `fgloc replay CAPTURE...`.

A live run: every port opened first (a bad one is one line and exit code 2), one capture per
source (`DIR/capture.<n>.fgcap`: every byte, before it is parsed), the parsed records in
`DIR/log.jsonl`, and the online tracker's usual outputs. The latency from the last byte of a
round's measurements to its estimates being written and shown is measured every round and
reported (the run summary, `status.json`'s `live.latency_ms`, Rerun's `plots/latency_ms/live`).
A replay runs the same decoders, merge and round cuts over the captured frames, with the
configuration, protocol and mapping the captures recorded, and gives the same estimates.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fgloc.core import stops
from fgloc.core.config import EstimatorConfig, config_yaml, explain
from fgloc.core.errors import ConfigError, NoAnchorsError
from fgloc.core.memory import Reservoir
from fgloc.core.records import Record, Truth
from fgloc.core.results import RoundResult
from fgloc.io.folder import OutputFolder
from fgloc.io.live.capture import (
    RX,
    CaptureError,
    CaptureWriter,
    Frame,
    capture_name,
    merged_frames,
    read_capture,
)
from fgloc.io.live.mapping import Mapping, check_sources, mapping_from_json
from fgloc.io.live.ports import Link, PortSpec, Sequencer, open_port, parse_port_spec
from fgloc.io.live.protocols import Decoder, SourceContext, decoder_for
from fgloc.io.logformat import PlausibilityLimits, ReadReport, record_line
from fgloc.io.names import CAPTURES, LIVE_LOG
from fgloc.io.outputs import AppendFile
from fgloc.pipeline.merge import IDLE_S, LiveStream, ReplayFrames
from fgloc.viz.base import NullVisualiser, Visualiser
from fgloc.viz.style import LATENCY, LINKS

LOG_NAME = "log.jsonl"
POLL_S = 0.1  # a live run sees a stop signal within this


@dataclass
class LiveOptions:
    protocol: str = "jsonl"
    duration_s: float | None = None  # stop after this long (host clock)
    until_idle_s: float | None = None  # stop once no byte arrived for this long
    idle_s: float = IDLE_S
    baud: int = 115200


@dataclass
class LiveResult:
    summary: Any  # fgloc.pipeline.loop.RunSummary
    latency_ms: dict[str, float]
    live: dict[str, Any]


class _LineSink:
    """`DIR/log.jsonl`: the parsed records, whole lines in one write per frame."""

    def __init__(self, path: Path, folder: OutputFolder) -> None:
        self.folder = folder  # held, with the run's outputs, until the sink closes
        try:
            folder.add(path.name, LIVE_LOG.group)
            self.file = AppendFile(path, exclusive=True)
        except BaseException:
            folder.close()
            raise

    def write(self, records: list[Record]) -> None:
        self.file.write_lines([record_line(r) for r in records])

    def close(self) -> None:
        self.file.close()
        self.folder.close()


class _LiveFrames:
    """The sequencer's frames, ending after `duration_s`, `until_idle_s` without bytes, or a
    signal (Ctrl-C, SIGTERM: `fgloc.core.stops`). At the end the links stop first, then every
    frame they captured is still handed out: a stopped run solves what it received, as its
    replay does."""

    def __init__(self, seq: Sequencer, opts: LiveOptions, links: list[Link]) -> None:
        self.seq, self.links = seq, links
        now = time.time()
        self.stop_at = now + opts.duration_s if opts.duration_s else None
        self.until_idle = opts.until_idle_s
        self.last_rx = now
        self.draining = False

    def next(self, deadline: float | None) -> Frame | bool | None:
        while not self.draining:
            ends = [s for s in (self.stop_at, self._idle_stop()) if s is not None]
            now = time.time()
            # woken every POLL_S to see a signal: a held one only sets a flag
            wait = min(d for d in (deadline, *ends, now + POLL_S) if d is not None)
            frame = self.seq.get(wait)
            if frame is not None:
                if frame.kind == RX:
                    self.last_rx = frame.t
                return frame
            now = time.time()
            if any(now >= s for s in ends) or stops.requested() is not None:
                self._stop_links()
            elif deadline is not None and now >= deadline:
                return None
        frame = self.seq.get(0.0)  # what the links captured before they stopped
        return False if frame is None else frame

    def _stop_links(self) -> None:
        for link in self.links:
            link.stop()
        for link in self.links:
            link.join(timeout=2.0)
        self.draining = True

    def _idle_stop(self) -> float | None:
        return None if self.until_idle is None else self.last_rx + self.until_idle


def _decoders(
    ports: list[PortSpec], protocol: str, mapping: Mapping, limits: PlausibilityLimits
) -> tuple[list[Decoder], list[str]]:
    """One decoder per port; `limits`: the configuration's plausibility bands."""
    anchors: set[str] = set()
    decoders, protocols = [], []
    for p in ports:
        name = p.protocol or protocol
        device = mapping.source_device(p.spec)
        ctx = SourceContext(p.spec, mapping, device, anchors, limits)
        decoders.append(decoder_for(name, ctx))
        protocols.append(name)
    specs = [p.spec for p in ports]
    check_sources(mapping, specs, needs_device=False)
    for p, d in zip(ports, decoders, strict=True):
        if d.needs_device and mapping.source_device(p.spec) is None:
            check_sources(mapping, [p.spec], needs_device=True)
    return decoders, protocols


def _clear_outputs(out: Path, captures: int, inputs: Sequence[Path] = ()) -> OutputFolder:
    """`out` locked and checked, fgloc's earlier captures (a live run) and `log.jsonl`
    removed, the new ones listed before they are written (`fgloc.io.folder`)."""
    folder = OutputFolder(out)
    folder.open([LIVE_LOG, CAPTURES] if captures else [LIVE_LOG], inputs)
    try:
        for i in range(captures):
            folder.add(capture_name(i), CAPTURES.group)
    except BaseException:
        folder.close()
        raise
    return folder


class _Latency:
    """Byte-to-estimate latency per round, and when each link's tracking resumed."""

    def __init__(self, stream: LiveStream, viz: Visualiser, clock: bool) -> None:
        self.stream, self.viz, self.clock = stream, viz, clock
        self.values = Reservoir()
        self.resume_s: list[float] = []
        self._pending = 0
        self._next_counts = -np.inf

    def __call__(self, result: RoundResult, summary: Any) -> None:
        if self.stream.round_arrival is None or not result.estimates:
            return
        scalar = getattr(self.viz, "scalar", None)
        if self.clock:
            ms = (time.time() - self.stream.round_arrival) * 1e3
            self.values.add(ms)
            if callable(scalar):
                scalar(f"{LATENCY}/live", ms, result.t)
        if callable(scalar) and result.t >= self._next_counts:
            self._next_counts = result.t + 1.0
            self._log_counts(scalar, result.t)
        while self._pending < len(self.stream.resumed):
            _, t_up = self.stream.resumed[self._pending]
            self.resume_s.append(self.stream.round_arrival - t_up)
            self._pending += 1

    def _log_counts(self, scalar: Any, t: float) -> None:
        """Each link's counts on Rerun's `plots/links/<n>/...`, once a second of log time."""
        for i, (link, dec) in enumerate(zip(self.stream.links, self.stream.decoders, strict=True)):
            scalar(f"{LINKS}/{i}/reconnects", link.reconnects, t)
            scalar(f"{LINKS}/{i}/gap_s", sum(link.gaps_s), t)
            for key in ("bad_frames", "garbage_bytes", "partial"):
                scalar(f"{LINKS}/{i}/{key}", dec.counts[key], t)

    def document(self) -> dict[str, float]:
        v = np.asarray(self.values.values)
        if not len(v):
            return {"rounds": 0}
        return {
            "rounds": int(self.values.count),
            "p50": round(float(np.percentile(v, 50)), 2),
            "p99": round(float(np.percentile(v, 99)), 2),
            "max": round(float(v.max()), 2),
        }


def track_live(
    specs: list[str],
    config: EstimatorConfig,
    out: Path,
    mapping: Mapping,
    opts: LiveOptions,
    viz: Visualiser | None = None,
    truth: Iterable[Truth] = (),
) -> LiveResult:
    """Track from live links until stopped (Ctrl-C, SIGTERM, `duration_s`, `until_idle_s`)."""

    ports = [parse_port_spec(s, opts.baud) for s in specs]
    decoders, protocols = _decoders(ports, opts.protocol, mapping, config.limits)
    conns = []
    try:
        for p in ports:
            conns.append(open_port(p))
    except BaseException:
        for c in conns:
            c.close()
        raise
    folder = _clear_outputs(out, len(ports))
    captures = [
        CaptureWriter(out / capture_name(i), _header(i, p, proto, mapping, config, opts))
        for i, (p, proto) in enumerate(zip(ports, protocols, strict=True))
    ]
    seq = Sequencer(captures)
    links = [
        Link(
            i,
            p,
            c,
            seq,
            d.start_bytes,
            getattr(d, "stream_command", b""),
            (d.poll_bytes, d.poll_period_s),
        )
        for i, (p, c, d) in enumerate(zip(ports, conns, decoders, strict=True))
    ]
    sink = _LineSink(out / LOG_NAME, folder)
    stream = LiveStream(_LiveFrames(seq, opts, links), decoders, sink, opts.idle_s)
    with stops.held():  # a signal ends the frames: what was received is solved first
        return _run(stream, specs, config, out, viz, list(truth), links, captures, sink, True)


def _run(
    stream: LiveStream,
    names: list[str],
    config: EstimatorConfig,
    out: Path,
    viz: Visualiser | None,
    truth: list[Truth],
    links: list[Link],
    captures: list[CaptureWriter],
    sink: _LineSink,
    clock: bool,
) -> LiveResult:

    viz = viz or NullVisualiser()
    latency = _Latency(stream, viz, clock)
    report = ReadReport(source=", ".join(names))

    def live_doc() -> dict[str, Any]:
        report.records = stream.records
        report.bad = sum(d.counts["bad_frames"] for d in stream.decoders)
        doc = stream.document(names)
        doc["latency_ms"] = latency.document()
        doc["resume_s"] = [round(s, 3) for s in latency.resume_s]
        return doc

    for link in links:
        link.start()
    try:
        summary = _online(
            (),
            config,
            report,
            out,
            viz,
            truth,
            cut=lambda _records, period: _rounds(stream, period),
            on_round=latency,
            extra_status=live_doc,
            problems=stream.problems,
        )
    finally:
        for link in links:
            link.stop()
        for link in links:
            link.join(timeout=2.0)
        for c in captures:
            c.close()
        sink.close()
    return LiveResult(summary, latency.document(), live_doc())


def _rounds(stream: LiveStream, period_s: float) -> Iterator[list[Record]]:
    """The stream's rounds; after the last, a signal that ended it stops the run (typed)."""
    yield from stream.rounds(period_s)
    stops.raise_if_requested()


def _online(*args: Any, problems: list[str], **kwargs: Any) -> Any:
    """`run_online`, and a run that never saw an anchor names what its sources did wrong."""
    from fgloc.pipeline.loop import run_online

    try:
        return run_online(*args, **kwargs)
    except NoAnchorsError as err:
        if not problems:
            raise
        raise NoAnchorsError(f"{err} What the sources did: {'; '.join(problems)}") from err


def _header(
    index: int,
    port: PortSpec,
    protocol: str,
    mapping: Mapping,
    config: EstimatorConfig,
    opts: LiveOptions,
) -> dict[str, Any]:
    return {
        "index": index,
        "source": port.spec,
        "protocol": protocol,
        "baud": port.baud,
        "mapping": mapping.to_json(),
        "config": config_yaml(config),
        "idle_s": opts.idle_s,
        "started": time.time(),
    }


def capture_paths(paths: list[Path]) -> list[Path]:
    """Capture files named, or every capture in a named folder."""
    out: list[Path] = []
    for p in paths:
        out += sorted(p.glob("capture.*.fgcap")) if p.is_dir() else [p]
    if not out:
        raise CaptureError(f"no capture files in {', '.join(map(str, paths))}")
    return out


def _capture_config(head: dict[str, Any], path: Path) -> EstimatorConfig:
    """The configuration a capture's header holds (the live run's, in full); one that is not
    valid (an edited or foreign capture) is a ConfigError naming the capture, one line."""
    import yaml
    from pydantic import ValidationError

    where = f"capture {path} (header): config"
    text = head.get("config")
    if not isinstance(text, str):
        raise ConfigError(f"{where}: missing, or not the text of a configuration")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        problem = getattr(err, "problem", None) or type(err).__name__
        raise ConfigError(f"{where}: not valid YAML ({problem})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: not a mapping of sections, a {type(data).__name__}")
    try:
        return EstimatorConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{where}: {explain(err, EstimatorConfig)}") from None


def replay(paths: list[Path], out: Path, viz: Visualiser | None = None) -> LiveResult:
    """Re-parse captures as the live run did and track: the same estimates, bit for bit."""
    captures = [read_capture(p) for p in capture_paths(paths)]
    captures.sort(key=lambda c: int(c.header.get("index", 0)))
    head = captures[0].header
    config = _capture_config(head, captures[0].path)
    mapping = mapping_from_json(head["mapping"], f"{captures[0].path} (header)")
    names = [str(c.header["source"]) for c in captures]
    ports = [
        PortSpec(n, n, int(c.header.get("baud", 0)), str(c.header["protocol"]))
        for n, c in zip(names, captures, strict=True)
    ]
    for i, c in enumerate(captures):
        c.frames = [Frame(f.seq, f.t, f.kind, f.data, i) for f in c.frames]
    decoders, _ = _decoders(ports, "jsonl", mapping, config.limits)
    sink = _LineSink(out / LOG_NAME, _clear_outputs(out, 0, [c.path for c in captures]))
    frames: Iterator[Frame] = merged_frames(captures)
    stream = LiveStream(ReplayFrames(frames), decoders, sink, float(head.get("idle_s", IDLE_S)))
    result = _run(stream, names, config, out, viz, [], [], [], sink, clock=False)
    result.live["truncated_captures"] = [str(c.path) for c in captures if c.truncated]
    return result
