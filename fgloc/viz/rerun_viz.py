"""Where a Rerun recording goes (a file, a spawned viewer, a viewer to connect to, or a
loopback server), and the visualiser the pipeline talks to: `TrackioView` (what is drawn,
`fgloc.viz.trackio_view`) behind the `Visualiser` interface.

A live target (spawn, connect, serve) is sent every round; a file gets its rows in columns,
a chunk per entity every `max_rows` rows and at the end. A target that cannot be opened (no
display to spawn a viewer on, a refused connect URL, a file in a folder that does not
exist) raises `VisualiserError`, one line, before the run starts; the CLI then runs without
the view. This and `trackio_view`, `trackio_layout`, `columns`, `rerun_network`, `rerun_plan`
and `snapshot` are the modules of fgloc that import rerun.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import rerun as rr
import rerun.blueprint as rrb

from fgloc.core.errors import VisualiserError
from fgloc.core.records import Truth
from fgloc.core.results import RoundResult
from fgloc.viz.base import Vec3
from fgloc.viz.trackio_layout import blueprint
from fgloc.viz.trackio_view import TrackioView

__all__ = ["RerunTarget", "RerunVisualiser", "blueprint"]

PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)
CONNECT_TIMEOUT_S = 2.0
SPAWN_WAIT_S = 10.0


@dataclass
class RerunTarget:
    """Where the recording goes: `spawn`, `save` (to `path`), `connect` (to `url`), `serve`."""

    mode: str
    path: str | None = None
    url: str | None = None
    port: int = 9876


class RerunVisualiser:
    """Streams a run to Rerun: the sink here, what is drawn in `TrackioView`."""

    def __init__(
        self,
        target: RerunTarget,
        recording_name: str = "fgloc",
        max_rows: int = 20_000,
        layout: rrb.Blueprint | None = None,
    ) -> None:
        """`layout`: a view of its own (a network's, a plan's), sent instead of the
        tracking view's blueprint."""
        self.target = target
        self.rec = rr.RecordingStream("fgloc", recording_id=recording_name)
        self._server: subprocess.Popen[bytes] | None = None
        self.live = target.mode != "save"
        self.lost = False  # the viewer went away: nothing more is sent
        self._open_sink()
        self._own_layout = layout is not None
        self.rec.send_blueprint(layout if layout is not None else blueprint())
        self.view = TrackioView(self.rec, max_rows)

    def _open_sink(self) -> None:
        mode = self.target.mode
        if mode == "save":
            self._save()
        elif mode == "spawn":
            self._spawn()
        elif mode == "connect":
            self._connect(self.target.url or "rerun+http://127.0.0.1:9876/proxy")
        elif mode == "serve":
            self._serve_loopback()
        else:
            raise VisualiserError(f"unknown --rerun mode '{mode}' (spawn, save, connect, serve)")

    def _save(self) -> None:
        if not self.target.path:
            raise VisualiserError("--rerun save needs a file: --rerun-file run.rrd")
        path = Path(self.target.path)
        if not path.parent.is_dir():
            raise VisualiserError(f"cannot write the recording {path}: no folder {path.parent}")
        try:
            self.rec.save(str(path))
        except (RuntimeError, OSError) as err:
            raise VisualiserError(f"cannot write the recording {path}: {err}") from err

    def _spawn(self) -> None:
        """A native viewer on this machine's display, listening on `target.port` (or a
        free port); its gRPC server binds to 127.0.0.1."""
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise VisualiserError(
                "cannot spawn a Rerun viewer: no display (DISPLAY and WAYLAND_DISPLAY unset); "
                "use --rerun serve or --rerun save"
            )
        port = self.target.port if self.target.port else _free_loopback_port()
        if _listening("127.0.0.1", port):  # a viewer is already up there: use it
            self._connect(f"rerun+http://127.0.0.1:{port}/proxy")
            return
        viewer = subprocess.Popen(
            [_rerun_executable(), "--bind", "127.0.0.1", "--port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer stays when the run ends
        )
        if not _wait_listening(viewer, port):
            viewer.kill()
            raise VisualiserError(
                f"the Rerun viewer did not start (exit code {viewer.wait()}); "
                "use --rerun serve or --rerun save"
            )
        self._connect(f"rerun+http://127.0.0.1:{port}/proxy")

    def _connect(self, url: str) -> None:
        """Stream to a running viewer, checked first: a refused URL fails here, not silently
        later."""
        try:
            parsed = urlparse(url)
            port = parsed.port or (443 if parsed.scheme == "rerun+https" else 9876)
        except ValueError as err:  # a port out of range or not a number, a broken host
            raise VisualiserError(f"not a Rerun viewer URL: {url} ({err})") from err
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or not parsed.hostname:
            raise VisualiserError(f"not a Rerun viewer URL: {url} (rerun+http://HOST:PORT/proxy)")
        if not _listening(parsed.hostname, port):
            raise VisualiserError(f"cannot connect to the Rerun viewer at {url}: refused")
        self.url = url
        self.rec.connect_grpc(url)

    def _serve_loopback(self) -> None:
        """A Rerun gRPC server bound to 127.0.0.1 only; the run streams into it. The server is
        the `rerun` installed beside this Python (else the one on PATH); it ends with fgloc,
        even when fgloc is killed (the kernel sends it SIGTERM when its parent dies)."""
        exe = _rerun_executable()
        port = self.target.port or _free_loopback_port()
        if _listening("127.0.0.1", port):
            raise VisualiserError(f"127.0.0.1:{port} is in use: --rerun-port 0 picks a free one")
        self._server = subprocess.Popen(
            [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
        )
        if not _wait_listening(self._server, port):
            self._server.kill()
            self._server.wait()
            self._server = None
            raise VisualiserError(
                f"the Rerun server did not start on 127.0.0.1:{port} (is the port in use? "
                "--rerun-port 0 picks a free one)"
            )
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.rec.connect_grpc(self.url)

    # -- Visualiser ----------------------------------------------------------------------

    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        self.view.setup(anchors, truth)
        self._send_blueprint()
        if self.live:
            self._send()

    def update(self, result: RoundResult) -> None:
        if self.lost:
            return
        self.view.update(result)
        if self.live:
            if self.view.new_nodes:  # their trails need the time range: a live view learns
                self._send_blueprint()  # of them as they come (a file, at the end)
            self._send()

    def _send_blueprint(self) -> None:
        if self._own_layout or self.lost:
            return
        self.rec.send_blueprint(blueprint(sorted(self.view.node_ids), self.view.eye()))
        self.view.new_nodes = False

    def scalar(self, path: str, value: float, t: float) -> None:
        """One value on a plot at log time `t` (a live run's link counts)."""
        if self.lost:
            return
        self.view.buf.scalar(path, t, value)
        if self.live:
            self._send()

    def finish(self) -> None:
        """After a complete run: flush, and keep a server up for the viewer until Ctrl-C."""
        self._flush()
        if self._server is not None:
            print(f"Rerun server on {self.url} (loopback only); Ctrl-C to stop")
            try:
                self._server.wait()
            finally:
                self.close()

    def _send(self, flush: bool = False) -> None:
        """Send the buffered rows (and flush the stream); a viewer or server gone away (its
        connection severed) is one line on stderr, and the run goes on without the view."""
        try:
            self.view.flush()
            if flush:
                self.rec.flush()
        except RuntimeError as err:
            self.lost = True
            print(f"fgloc: rerun: the view is gone ({err}); the run goes on", file=sys.stderr)

    def _flush(self) -> None:
        if self.lost:
            return
        if self.view.new_nodes:
            self._send_blueprint()
        self._send(flush=True)

    def close(self) -> None:
        """Send what is buffered, stop the server if this visualiser started one (always
        called, idempotent)."""
        self._flush()
        server, self._server = self._server, None
        if server is None or server.poll() is not None:
            return
        self.lost = True  # nothing is sent to a stopped server
        stop_process(server)


def stop_process(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM, and SIGKILL after 5 s; reaped either way."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _rerun_executable() -> str:
    """The viewer binary rerun-sdk installs (`rerun_cli/rerun`): run directly, so stopping
    the process stops the viewer (the `rerun` script beside this Python runs it as a child,
    which outlives a terminated script); else that script, else `rerun` on PATH."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    on_path = shutil.which("rerun")
    if on_path is None:
        raise VisualiserError(
            "no 'rerun' executable beside this Python or on PATH (it comes with rerun-sdk)"
        )
    return on_path


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _die_with_parent() -> None:
    """In the child before exec: ask Linux to send SIGTERM when the parent dies."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _wait_listening(process: subprocess.Popen[bytes], port: int) -> bool:
    """Whether `process` listens on 127.0.0.1:`port` within `SPAWN_WAIT_S` (False: it
    exited, or did not in time)."""
    deadline = time.monotonic() + SPAWN_WAIT_S
    while not _listening("127.0.0.1", port):
        if process.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            return True
    except OSError:
        return False
