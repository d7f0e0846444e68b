"""The Rerun view of a run: anchors, the UAV's path, each node's estimate with its covariance
ellipsoid and truth, the ranges of each round as lines, and per-node range residual plots.

Entity tree: `world/anchors` (static), `world/nodes/<id>` (estimate and ellipsoid),
`world/trails/<id>` (estimated path), `world/truth/<id>`, `world/edges` (this round's ranges),
`plots/residuals/<id>`. One timeline, `time` (seconds of the log's clock).
This is the only module of fgloc that imports rerun.
"""

from __future__ import annotations

import ctypes
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from fgloc.errors import VisualiserError
from fgloc.measurements import Estimate, Truth
from fgloc.results import RoundResult
from fgloc.viz.base import Vec3

TIMELINE = "time"
SIGMA_SCALE = 2.0  # ellipsoids at two sigma
ANCHOR_COLOR = (230, 160, 20)
UAV_COLOR = (40, 120, 255)
NODE_COLOR = (40, 200, 90)
TRUTH_COLOR = (150, 150, 150)
EDGE_COLOR = (255, 80, 80, 90)
ANCHOR_LINK_COLOR = (230, 160, 20, 60)  # a TDoA tag to the anchors it used
POOR_GEOMETRY_COLOR = (255, 40, 40, 160)
PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


def blueprint() -> rrb.Blueprint:
    """The default layout: the 3-D world on the left; on the right the range residuals,
    and for TDoA tags their GDOP and the anchors each used at the cursor (red: flagged)."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="world",
                origin="world",
                time_ranges=rrb.VisibleTimeRange(
                    TIMELINE,
                    start=rrb.TimeRangeBoundary.cursor_relative(seconds=-20.0),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="range residuals (m)", origin="plots/residuals"),
                rrb.TimeSeriesView(name="TDoA tags: GDOP", origin="plots/gdop"),
                rrb.Spatial3DView(
                    name="TDoA tags: anchors used",
                    origin="/",
                    contents=["+ /world/anchors", "+ /world/nodes/**", "+ /tdoa/**"],
                ),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass
class RerunTarget:
    """Where the recording goes: `spawn`, `save` (to `path`), `connect` (to `url`), `serve`."""

    mode: str
    path: str | None = None
    url: str | None = None
    port: int = 9876


class RerunVisualiser:
    """Streams a run to Rerun."""

    def __init__(self, target: RerunTarget, recording_name: str = "fgloc") -> None:
        self.target = target
        self.rec = rr.RecordingStream("fgloc", recording_id=recording_name)
        self._server: subprocess.Popen[bytes] | None = None
        self._anchors: dict[str, Vec3] = {}
        self._open_sink()
        self.rec.send_blueprint(blueprint())

    def _open_sink(self) -> None:
        mode = self.target.mode
        if mode == "save":
            if not self.target.path:
                raise VisualiserError("--rerun save needs a file: --rerun-file run.rrd")
            Path(self.target.path).parent.mkdir(parents=True, exist_ok=True)
            try:
                self.rec.save(self.target.path)
            except RuntimeError as err:
                raise VisualiserError(f"cannot write {self.target.path}: {err}") from err
        elif mode == "spawn":
            self.rec.spawn()
        elif mode == "connect":
            self.rec.connect_grpc(self.target.url)
        elif mode == "serve":
            self._serve_loopback()
        else:
            raise VisualiserError(f"unknown --rerun mode '{mode}' (spawn, save, connect, serve)")

    def _serve_loopback(self) -> None:
        """A Rerun gRPC server bound to 127.0.0.1 only; the run streams into it. The server is
        the `rerun` installed beside this Python (else the one on PATH); it ends with fgloc,
        even when fgloc is killed (the kernel sends it SIGTERM when its parent dies)."""
        exe = _rerun_executable()
        port = self.target.port or _free_loopback_port()
        self._server = subprocess.Popen(
            [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
        )
        time.sleep(1.0)
        if self._server.poll() is not None:
            raise VisualiserError(
                f"the Rerun server did not start on 127.0.0.1:{port} (is the port in use? "
                "--rerun-port 0 picks a free one)"
            )
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.rec.connect_grpc(self.url)

    # -- Visualiser ----------------------------------------------------------------------

    def setup(self, anchors: Mapping[str, Vec3], truth: Sequence[Truth]) -> None:
        self._anchors = dict(anchors)
        if anchors:
            self.rec.log(
                "world/anchors",
                rr.Points3D(
                    list(anchors.values()),
                    labels=list(anchors.keys()),
                    colors=ANCHOR_COLOR,
                    radii=0.25,
                ),
                static=True,
            )
        self._send_truth(truth)

    def _send_truth(self, truth: Sequence[Truth]) -> None:
        """All truth in one bulk send per node (columnar)."""
        per_node: dict[str, list[Truth]] = defaultdict(list)
        for rec in truth:
            per_node[rec.id].append(rec)
        for node_id, rows in per_node.items():
            rows.sort(key=lambda r: r.t)
            self.rec.send_columns(
                f"world/truth/{node_id}",
                indexes=[rr.TimeColumn(TIMELINE, duration=[r.t for r in rows])],
                columns=rr.Points3D.columns(
                    positions=[r.xyz for r in rows], colors=[TRUTH_COLOR] * len(rows)
                ),
            )

    def update(self, result: RoundResult) -> None:
        self.rec.set_time(TIMELINE, duration=result.t)
        positions = {}
        for est in result.estimates:
            color = UAV_COLOR if est.id == "uav" else NODE_COLOR
            positions[est.id] = est.xyz
            self.rec.log(
                f"world/nodes/{est.id}", rr.Points3D([est.xyz], labels=[est.id], colors=color)
            )
            self.rec.log(f"world/trails/{est.id}", rr.Points3D([est.xyz], colors=color, radii=0.05))
            if est.cov is not None:
                self.rec.log(f"world/nodes/{est.id}/cov", _ellipsoid(est.xyz, est.cov, color))
            if "gdop" in est.extra:
                self._anchors_used(est)
        strips = [
            [positions[r.a], positions[r.b]]
            for r in result.residuals
            if r.a in positions and r.b in positions
        ]
        self.rec.log("world/edges", rr.LineStrips3D(strips, colors=EDGE_COLOR, radii=0.02))
        per_node: dict[str, list[float]] = defaultdict(list)
        for r in result.residuals:
            for node_id in (r.a, r.b):
                if node_id != "uav":
                    per_node[node_id].append(r.residual_m)
        for node_id, values in per_node.items():
            self.rec.log(f"plots/residuals/{node_id}", rr.Scalars(float(np.mean(values))))

    def scalar(self, path: str, value: float, t: float) -> None:
        """One value on a plot at log time `t` (a live run's latency and link counts)."""
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.log(path, rr.Scalars(float(value)))

    def _anchors_used(self, est: Estimate) -> None:
        """A TDoA tag's anchors as lines from it (red when flagged poor geometry) and its
        GDOP as a plot."""
        used = [self._anchors[a] for a in est.extra.get("anchors", ()) if a in self._anchors]
        color = POOR_GEOMETRY_COLOR if est.extra.get("poor_geometry") else ANCHOR_LINK_COLOR
        self.rec.log(
            f"tdoa/{est.id}/anchors",
            rr.LineStrips3D([[est.xyz, p] for p in used], colors=color, radii=0.01),
        )
        if est.extra["gdop"] is not None:
            self.rec.log(f"plots/gdop/{est.id}", rr.Scalars(float(est.extra["gdop"])))

    def finish(self) -> None:
        """After a complete run: flush, and keep a server up for the viewer until Ctrl-C."""
        self.rec.flush()
        if self._server is not None:
            print(f"Rerun server on {self.url} (loopback only); Ctrl-C to stop")
            try:
                self._server.wait()
            finally:
                self.close()

    def close(self) -> None:
        """Stop the server, if this visualiser started one (always called, idempotent)."""
        self.rec.flush()
        server, self._server = self._server, None
        if server is None or server.poll() is not None:
            return
        server.terminate()
        try:
            server.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def _rerun_executable() -> str:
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


def _ellipsoid(
    center: Vec3, cov: Sequence[Sequence[float]], color: tuple[int, ...]
) -> rr.Ellipsoids3D:
    w, V = np.linalg.eigh(np.asarray(cov, dtype=float))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    half = SIGMA_SCALE * np.sqrt(np.maximum(w, 1e-8))
    return rr.Ellipsoids3D(
        centers=[center],
        half_sizes=[half],
        quaternions=[rr.Quaternion(xyzw=_quat_xyzw(V))],
        colors=[(*color[:3], 60)],
        fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
    )


def _quat_xyzw(R: np.ndarray) -> list[float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        return [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = s / 4
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return q
