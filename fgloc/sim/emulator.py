"""A device emulator: a scenario played in real time as UWB devices on pseudo-terminals or
TCP ports on loopback, in any of the protocols, for tests and demos.

`jsonl` is one device (a gateway) sending every record of the scenario at its own time.
The DWM1001 protocols are one device per node that measures: each group of ranges a node
measured at one time is one frame (a `lec` line, or the answer to a `dwm_loc_get` poll),
with the newest GPS fix of the node not yet reported as its POS; anchors' frames carry their
surveyed positions. Device IDs are `0x1000 + i` over the sorted node IDs, written to
`mapping.yaml` beside the info file. Records the DWM1001 cannot carry (altitudes) are left
out and counted.

A device starts playing when its client is there (a pty whose settings a program changed,
or that sent bytes; a TCP connection; the shell's `lec`; the first poll), or after
`start_timeout_s`. `noise` puts random bytes before a share of the frames and cuts another
share short (a noisy link). `unplug_at`/`unplug_for` take every device away for a while as a USB
unplug does: the pty closes (its /dev/pts goes; the stable link in `link_dir`, like a
/dev/serial/by-id name, points at the new one on return) or the TCP port stops listening.
"""

from __future__ import annotations

import json
import os
import random
import socket
import termios
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgloc.core.errors import OutputError
from fgloc.core.records import Altitude, Anchor, Fix, Range, Record, record_time
from fgloc.io.live.protocols import DeviceReport, Ranged
from fgloc.io.live.protocols.dwm_tlv import LOC_GET, encode_response
from fgloc.io.logformat import record_line
from fgloc.io.names import safe_name
from fgloc.io.outputs import write_text_atomic


@dataclass
class DeviceScript:
    """What one emulated device sends: (scenario time, bytes) in order."""

    name: str
    frames: list[tuple[float, bytes]] = field(default_factory=list)
    reports: list[tuple[float, DeviceReport]] = field(default_factory=list)


def device_ids(records: list[Record]) -> dict[str, str]:
    """Node -> device ID (4 hex digits), over the sorted node IDs."""
    nodes: set[str] = set()
    for r in records:
        if isinstance(r, Range):
            nodes |= {r.a, r.b}
        elif isinstance(r, Anchor | Fix):
            nodes.add(r.id)
    return {n: f"{0x1000 + i:04X}" for i, n in enumerate(sorted(nodes))}


def mapping_document(records: list[Record], devices: list[DeviceScript], specs: list[str]) -> dict:
    ids = device_ids(records)
    anchors = {r.id for r in records if isinstance(r, Anchor)}
    return {
        "devices": {ids[n]: {"node": n, "anchor": n in anchors} for n in sorted(ids)},
        "sources": {s: ids[d.name] for s, d in zip(specs, devices, strict=True)},
        "fix_sigma_m": next(
            (
                float(r.sigma)
                for r in records
                if isinstance(r, Fix) and isinstance(r.sigma, float | int)
            ),
            0.5,
        ),
    }


def jsonl_script(records: list[Record]) -> list[DeviceScript]:
    dev, clock = DeviceScript("log"), 0.0
    for r in records:
        t = record_time(r)
        clock = clock if t is None else max(clock, t)
        dev.frames.append((clock, record_line(r).encode()))
    return [dev]


def dwm_reports(records: list[Record], only: set[str] | None = None) -> list[DeviceScript]:
    """Per measuring node, its frames: the ranges it measured at one time, with its newest
    fix not yet reported."""
    ids = device_ids(records)
    anchors = {r.id: r.xyz for r in records if isinstance(r, Anchor)}
    groups: dict[tuple[str, float], list[Range]] = {}
    fixes: dict[str, list[Fix]] = {}
    for r in records:
        if isinstance(r, Range):
            groups.setdefault((r.a, r.t), []).append(r)
        elif isinstance(r, Fix):
            fixes.setdefault(r.id, []).append(r)
    scripts: dict[str, DeviceScript] = {}
    for (node, t), ranges in sorted(groups.items(), key=lambda kv: kv[0][1]):
        if only is not None and node not in only:
            continue
        dev = scripts.setdefault(node, DeviceScript(node))
        pending = [f for f in fixes.get(node, []) if f.t <= t]
        pos = None
        if pending:
            pos = pending[-1].xyz
            fixes[node] = [f for f in fixes[node] if f.t > t]
        ranged = tuple(
            Ranged(ids[r.b], anchors.get(r.b, (0.0, 0.0, 0.0)), round(r.range, 2)) for r in ranges
        )
        dev.reports.append((t, DeviceReport(ranged, pos, 50 if pos else 0)))
    return [scripts[n] for n in sorted(scripts)]


def lec_line(report: DeviceReport) -> bytes:
    parts = ["DIST", str(len(report.ranged))]
    for i, r in enumerate(report.ranged):
        x, y, z = r.xyz or (0.0, 0.0, 0.0)
        parts += [f"AN{i}", r.device, f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{r.distance_m:.2f}"]
    if report.pos is not None:
        parts += ["POS", *(f"{v:.2f}" for v in report.pos), str(report.pos_qf)]
    return (",".join(parts) + "\r\n").encode()


def _remove_own_link(link: Path, target: str | None = None) -> None:
    """Remove `link` if it is a symbolic link (to `target`, if given): the emulator's own; a
    file or folder there, or a link elsewhere, is left as it is."""
    try:
        if link.is_symlink() and (target is None or os.readlink(link) == target):
            link.unlink()
    except FileNotFoundError:
        pass
    except OSError as err:
        raise OutputError(f"cannot remove the emulator's link {link}: {err}") from err


class _Transport:
    """One device's end of a link: a pty (with a stable symlink) or a TCP listener."""

    def __init__(self, kind: str, name: str, link_dir: Path, tcp: tuple[str, int] | None):
        self.kind, self.name, self.link_dir, self.tcp = kind, name, link_dir, tcp
        self.fd: int | None = None
        self.slave: int | None = None
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None
        self.attrs: Any = None
        self.linked: str | None = None  # the pty the stable link points at
        self.sent = bytearray()
        self.dropped = 0

    @property
    def spec(self) -> str:
        if self.kind == "pty":  # one plain name per node ID, inside link_dir (`safe_name`)
            return str(self.link_dir / f"dev-{safe_name(self.name)}")
        assert self.tcp is not None
        return f"socket://{self.tcp[0]}:{self.tcp[1]}"

    def plug(self) -> None:
        if self.kind == "pty":
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.fd, self.slave, self.attrs = master, slave, termios.tcgetattr(slave)
            link = Path(self.spec)
            tmp = link.with_name(link.name + ".new")
            _remove_own_link(tmp)
            if os.path.lexists(link) and not link.is_symlink():  # only ever a link of ours
                raise OutputError(f"{link} is not the emulator's link: move it")
            self.linked = os.ttyname(slave)
            try:
                tmp.symlink_to(self.linked)
                os.replace(tmp, link)
            except OSError as err:
                raise OutputError(f"cannot link {link}: {err}") from err
        else:
            assert self.tcp is not None
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(self.tcp)
            srv.listen(1)
            srv.setblocking(False)
            self.server = srv

    def unplug(self) -> None:
        for fd in (self.fd, self.slave):
            if fd is not None:
                os.close(fd)
        self.fd = self.slave = None
        if self.kind == "pty":
            _remove_own_link(Path(self.spec), self.linked)
        for s in (self.client, self.server):
            if s is not None:
                s.close()
        self.client = self.server = None

    def attached(self) -> bool:
        """Whether a client has the port (a pty's settings changed, a TCP client came)."""
        if self.kind == "pty":
            return self.slave is not None and termios.tcgetattr(self.slave) != self.attrs
        self._accept()
        return self.client is not None

    def _accept(self) -> None:
        if self.server is None:
            return
        try:
            conn, _ = self.server.accept()
        except BlockingIOError:
            return
        if self.client is not None:
            self.client.close()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self.client = conn

    def read(self) -> bytes:
        try:
            if self.kind == "pty" and self.fd is not None:
                return os.read(self.fd, 4096)
            self._accept()
            if self.client is not None:
                data = self.client.recv(4096)
                if not data:
                    self.client.close()
                    self.client = None
                return data
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""
        return b""

    def write(self, data: bytes) -> None:
        try:
            if self.kind == "pty" and self.fd is not None:
                n = os.write(self.fd, data)
            elif self.client is not None:
                n = self.client.send(data)
            else:
                n = 0
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            n = 0
            self.client = None
        self.sent += data[:n]
        self.dropped += len(data) - n


@dataclass
class EmulatorOptions:
    protocol: str = "jsonl"
    transport: str = "pty"  # or tcp
    tcp: tuple[str, int] = ("127.0.0.1", 0)
    link_dir: Path = Path(".")
    info: Path | None = None
    speed: float = 1.0
    unplug_at: float | None = None  # scenario seconds after the start
    unplug_for: float = 1.0
    start_timeout_s: float = 30.0
    devices: set[str] | None = None
    noise: float = 0.0  # share of frames with garbage before them, and of frames cut short
    unplug_devices: set[str] | None = None  # the devices unplugged (None: all)
    seed: int = 0


class Emulator:
    """Plays scripts on transports in real time, answering polls and shell commands."""

    def __init__(self, records: list[Record], opts: EmulatorOptions) -> None:
        self.opts = opts
        self.records = records
        self.rng = random.Random(opts.seed)
        if opts.protocol == "jsonl":
            self.scripts = jsonl_script(records)
        else:
            self.scripts = dwm_reports(records, opts.devices)
            for s in self.scripts:
                s.frames = [
                    (t, lec_line(r) if opts.protocol == "dwm1001-shell" else encode_response(r))
                    for t, r in s.reports
                ]
        self.skipped = sum(isinstance(r, Altitude) for r in records) * (opts.protocol != "jsonl")
        opts.link_dir.mkdir(parents=True, exist_ok=True)
        host, port = opts.tcp
        self.transports = [
            _Transport(opts.transport, s.name, opts.link_dir, (host, port + i) if port else None)
            for i, s in enumerate(self.scripts)
        ]
        self.streaming = [opts.protocol in ("jsonl", "dwm1001-tlv")] * len(self.scripts)
        self.inbox = [bytearray() for _ in self.scripts]
        self.heard = [0] * len(self.scripts)
        self.attached = [False] * len(self.scripts)
        self.latest: list[bytes | None] = [None] * len(self.scripts)
        self.info: dict[str, Any] = {"protocol": opts.protocol, "skipped_records": self.skipped}

    def run(self) -> dict[str, Any]:
        for tr in self.transports:
            tr.plug()
        specs = [tr.spec for tr in self.transports]
        if self.opts.protocol != "jsonl" and self.opts.info is not None:
            mapping = self.opts.info.with_name("mapping.yaml")
            doc = mapping_document(self.records, self.scripts, specs)
            write_text_atomic(mapping, json.dumps(doc, indent=2) + "\n")
            self.info["mapping"] = str(mapping)
        self.info["sources"] = specs
        self._write_info()
        self._wait_attached()
        t_first = min((s.frames[0][0] for s in self.scripts if s.frames), default=0.0)
        start = time.time()
        self.info.update(t_first=t_first, t0_wall=start)
        self._write_info()
        self._play(start, t_first)
        time.sleep(0.3)
        for tr in self.transports:
            tr.unplug()
        self.info["sent_bytes"] = [len(tr.sent) for tr in self.transports]
        self.info["dropped_bytes"] = [tr.dropped for tr in self.transports]
        self.info["finished_wall"] = time.time()
        self._write_info()
        return self.info

    def _wait_attached(self) -> None:
        end = time.monotonic() + self.opts.start_timeout_s
        while time.monotonic() < end:
            self._serve_input()
            self.attached = [
                a or tr.attached() or bool(self.heard[i])
                for i, (a, tr) in enumerate(zip(self.attached, self.transports, strict=True))
            ]
            if all(self.attached):
                return
            time.sleep(0.005)

    def _play(self, start: float, t_first: float) -> None:
        events = sorted(
            (t, i, k) for i, s in enumerate(self.scripts) for k, (t, _) in enumerate(s.frames)
        )
        unplugged, back_at = False, None
        unplug_at = self.opts.unplug_at
        for t, i, k in events:
            due = start + (t - t_first) / self.opts.speed
            while True:
                now = time.time()
                if unplug_at is not None and not unplugged and now >= start + unplug_at:
                    self._unplug()
                    unplugged, back_at = True, time.time() + self.opts.unplug_for
                if back_at is not None and now >= back_at:
                    self._replug()
                    back_at = None
                if now >= due:
                    break
                self._serve_input(min(due - now, 0.005))
            if back_at is not None and self._away(i):  # away: what it measured is lost
                continue
            self._emit(i, self.scripts[i].frames[k][1])
            self._serve_input(0.0)

    def _emit(self, i: int, data: bytes) -> None:
        if self.opts.noise and self.rng.random() < self.opts.noise:  # a noisy line
            data = self.rng.randbytes(self.rng.randint(1, 40)) + data
        if self.opts.noise and self.rng.random() < self.opts.noise:  # a frame cut short
            data = data[: self.rng.randrange(max(len(data), 1))]
        if self.opts.protocol == "dwm1001-tlv":
            self.latest[i] = data  # the answer to the next poll
        elif self.streaming[i]:
            self.transports[i].write(data)

    def _serve_input(self, wait: float = 0.0) -> None:
        if wait > 0:
            time.sleep(wait)
        for i, tr in enumerate(self.transports):
            data = tr.read()
            if not data:
                continue
            self.inbox[i] += data
            self.heard[i] += len(data)
            self._commands(i)

    def _commands(self, i: int) -> None:
        box, tr = self.inbox[i], self.transports[i]
        if self.opts.protocol == "dwm1001-tlv":
            while (n := box.find(LOC_GET)) >= 0:
                del box[: n + len(LOC_GET)]
                tr.write(self.latest[i] or b"\x40\x01\x00")
            del box[:-1]
        elif self.opts.protocol == "dwm1001-shell":
            if b"\r\r" in box and not self.streaming[i]:
                tr.write(b"\r\ndwm> ")
            if b"lec\r" in box:
                tr.write(b"lec\r\n")
                self.streaming[i] = True
                box.clear()
            del box[:-8]
        else:
            box.clear()

    def _away(self, i: int) -> bool:
        only = self.opts.unplug_devices
        return only is None or self.scripts[i].name in only

    def _unplug(self) -> None:
        self.info["unplug"] = {
            "at_wall": time.time(),
            "sent_before": [len(tr.sent) for tr in self.transports],
            "devices": [s.name for i, s in enumerate(self.scripts) if self._away(i)],
        }
        time.sleep(0.2)  # what was written drains to the reader first, as a UART's FIFO does
        for i, tr in enumerate(self.transports):
            if self._away(i):
                tr.unplug()
        self.info["unplug"]["down_wall"] = time.time()
        self._write_info()

    def _replug(self) -> None:
        for i, tr in enumerate(self.transports):
            if self._away(i):
                tr.plug()
                self.streaming[i] = self.opts.protocol in ("jsonl", "dwm1001-tlv")
                self.inbox[i].clear()
        self.info["unplug"]["back_wall"] = time.time()
        self._write_info()

    def _write_info(self) -> None:
        if self.opts.info is None:
            return
        write_text_atomic(self.opts.info, json.dumps(self.info, indent=2) + "\n")
