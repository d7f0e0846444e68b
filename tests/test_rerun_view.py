"""What the Rerun view logs (without a viewer), and a view that cannot be opened: one line,
and the run goes on without it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from fgloc.core.config import load_config
from fgloc.core.errors import VisualiserError
from fgloc.core.records import Estimate, Range
from fgloc.core.results import RANGE_FLAGS, NodeDiagnostics, RangeResidual, RoundResult
from fgloc.estimator.online import OnlineTracker
from fgloc.io.logformat import record_to_json
from fgloc.pipeline.loop import SYSTEMS
from fgloc.viz import style
from fgloc.viz.columns import ColumnBuffer
from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser
from fgloc.viz.trackio_view import STALE_S, TrackioView
from tests.helpers import anchors_square, static_ranges

ANCHORS = {"beacon1": (0.0, 0.0, 0.0), "beacon2": (10.0, 0.0, 0.0)}


def _view() -> TrackioView:
    rec = rr.RecordingStream("fgloc-test", recording_id="view")
    rec.memory_recording()  # nothing leaves the process
    view = TrackioView(rec)
    view.setup(ANCHORS, [])
    return view


def _round(t: float) -> RoundResult:
    cov = ((0.04, 0.0, 0.0), (0.0, 0.04, 0.0), (0.0, 0.0, 0.01))
    estimates = [
        Estimate(t, "uav", (5.0, -5.0, 10.0), cov, extra={"hop": 0}),
        Estimate(t - 0.05, "w1", (5.0, 5.0, 1.0), cov, extra={"hop": 2}),
    ]
    residuals = [
        RangeResidual(t, "uav", "beacon1", 12.0, 0.05, 0.1),
        RangeResidual(t, "uav", "w1", 10.0, 0.25, 0.1, 0.6, 0.3, 0.12, "nlos"),
        RangeResidual(t, "w1", "uav", 30.0, 20.0, 0.1, 0.0, 20.0, 0.15, "outlier"),
    ]
    diagnostics = {"w1": NodeDiagnostics(0.5, True, 0.2)}
    return RoundResult(t, estimates, residuals, 0.004, diagnostics=diagnostics)


def test_columns_keep_rows_of_any_length_and_refuse_uneven_components() -> None:
    rec = rr.RecordingStream("fgloc-test", recording_id="columns")
    rec.memory_recording()
    buf = ColumnBuffer(rec, max_rows=3)
    buf.add("never", rr.Points3D, 0.0, positions=[], colors=[])
    assert buf.pending("never") == ([], [], {})  # nothing shown yet: nothing to clear
    buf.add("p", rr.Points3D, 0.0, positions=[(0, 0, 0), (1, 1, 1)], colors=[(1, 2, 3)] * 2)
    buf.add("p", rr.Points3D, 1.0, positions=[], colors=[])
    assert buf.pending("p")[:2] == ([0.0, 1.0], [2, 0])
    buf.add("p", rr.Points3D, 2.0, positions=[(2, 2, 2)], colors=[(1, 2, 3)])
    assert buf.pending("p")[0] == []  # the third row sent them as one chunk
    with pytest.raises(ValueError, match="different lengths"):
        buf.add("p", rr.Points3D, 3.0, positions=[(0, 0, 0)], colors=[])
    with pytest.raises(ValueError, match="same components"):
        buf.add("p", rr.Points3D, 3.0, positions=[(0, 0, 0)])


def test_a_round_draws_its_ranges_with_anchors_and_one_estimate_per_node() -> None:
    view = _view()
    view.update(_round(1.0))
    times, lengths, comps = view.buf.pending(style.RANGES)
    assert times == [1.0] and lengths == [3]  # uav-beacon1 drawn: an anchor end
    assert comps["strips"][0] == [(5.0, -5.0, 10.0), ANCHORS["beacon1"]]
    assert comps["colors"][0] == style.residual_color(0.5)
    assert comps["colors"][1] == style.residual_color(2.5)  # 0.25 m at 0.1 m
    assert comps["colors"][2] == style.GATED
    times, lengths, comps = view.buf.pending(f"{style.NODES}/w1")
    assert times == [0.95] and lengths == [1]  # at the estimate's own time
    assert comps["labels"] == ["w1"] and comps["colors"] == [style.HOP2.color]
    assert view.buf.pending(f"{style.NODES}/w1/cov")[1] == [1]


def test_residuals_are_per_link_in_sigmas_clipped_with_their_flags_counted() -> None:
    view = _view()
    view.update(_round(1.0))
    link = style.link_name("uav", "w1")
    assert view.buf.pending(f"{style.RESIDUALS}/{link}")[2]["scalars"] == [2.5, 4.0]
    assert view.buf.pending(f"{style.RESIDUALS}/{link}/flagged")[2]["scalars"] == [2.5, 4.0]
    assert view.buf.pending(f"{style.WEIGHTS}/{link}")[2]["scalars"] == [0.6, 0.0]
    counts = {
        name: view.buf.pending(f"{style.FLAG_COUNTS}/{name}")[2]["scalars"]
        for name in ("gated", "nlos", "downweighted", "beyond_clip")
    }
    assert counts == {"gated": [1], "nlos": [1], "downweighted": [0], "beyond_clip": [1]}
    innovation = view.buf.pending(f"{style.INNOVATION}/w1")[2]["scalars"]
    assert innovation == pytest.approx([np.sqrt(((0.3 / 0.12) ** 2 + (20 / 0.15) ** 2) / 2)])
    assert view.buf.pending(f"{style.MOTION}/w1/turn")[2]["scalars"] == [1.0]
    assert view.buf.pending(f"{style.SINCE_MEASURED}/w1")[2]["scalars"] == [0.2]
    assert view.buf.pending(f"{style.LATENCY}/estimator")[2]["scalars"] == [4.0]


def test_a_node_no_longer_estimated_leaves_the_view() -> None:
    view = _view()
    view.update(_round(1.0))
    later = RoundResult(1.0 + STALE_S + 0.5, [], [])
    view.update(later)
    times, lengths, _ = view.buf.pending(f"{style.NODES}/w1")
    assert times == [0.95, later.t] and lengths == [1, 0]


def test_the_tracker_reports_its_gated_ranges_and_weights() -> None:
    """A range 5 m too long fails the innovation test: it comes back flagged "outlier",
    with weight 0, beside the ranges in the graph."""
    anchors = anchors_square()
    records: list = [*anchors, *static_ranges("n", (6.0, 7.0, 1.0), anchors, np.arange(0, 8, 0.2))]
    tracker = OnlineTracker(load_config(), plugins=SYSTEMS)
    for k in range(0, len(records), 4):
        tracker.update(records[k : k + 4])
    far = np.linalg.norm(np.subtract((6.0, 7.0, 1.0), anchors[0].xyz))
    result = tracker.update([Range(8.0, "n", anchors[0].id, float(far) + 5.0)])
    (flagged,) = [r for r in result.residuals if r.flag == "outlier"]
    assert flagged.weight == 0.0 and flagged.innovation_m == pytest.approx(5.0, abs=0.3)
    assert all(r.flag in RANGE_FLAGS for r in result.residuals)
    assert result.diagnostics["n"].since_measured_s >= 0.0


def test_a_recording_in_a_missing_folder_is_refused_in_one_line(tmp_path: Path) -> None:
    with pytest.raises(VisualiserError, match="no folder"):
        RerunVisualiser(RerunTarget("save", path=str(tmp_path / "nope" / "run.rrd")))


def test_spawn_without_a_display_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(VisualiserError, match="no display"):
        RerunVisualiser(RerunTarget("spawn"))


def test_a_refused_connect_url_is_refused() -> None:
    with pytest.raises(VisualiserError, match="refused"):
        RerunVisualiser(RerunTarget("connect", url="rerun+http://127.0.0.1:9/proxy"))
    with pytest.raises(VisualiserError, match="not a Rerun viewer URL"):
        RerunVisualiser(RerunTarget("connect", url="http://127.0.0.1:9/x"))


@pytest.mark.parametrize(
    "options",
    [
        ["--rerun", "connect", "--rerun-url", "rerun+http://127.0.0.1:9/proxy"],
        ["--rerun", "spawn"],
        ["--rerun", "save", "--rerun-file", "/nonexistent-folder/run.rrd"],
    ],
)
def test_the_run_goes_on_without_a_view_that_cannot_open(
    tmp_path: Path, options: list[str]
) -> None:
    log = tmp_path / "log.jsonl"
    anchors = anchors_square()
    records = [*anchors, *static_ranges("n", (6.0, 7.0, 1.0), anchors, np.arange(0, 4, 0.2))]
    log.write_text("".join(json.dumps(record_to_json(r)) + "\n" for r in records))
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    run = subprocess.run(
        [sys.executable, "-m", "fgloc", "track", str(log), "--out", str(tmp_path / "o")] + options,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    lines = [ln for ln in run.stderr.splitlines() if "rerun" in ln]
    assert len(lines) == 1 and "the run goes on without the view" in lines[0], run.stderr
    assert (tmp_path / "o" / "estimates.jsonl").stat().st_size > 0


def test_a_served_view_listens_on_loopback_only() -> None:
    import psutil

    viz = RerunVisualiser(RerunTarget("serve", port=0))
    try:
        assert viz._server is not None
        server = psutil.Process(viz._server.pid)  # `rerun` runs the viewer binary beneath it
        listening = [
            c.laddr
            for p in [server, *server.children(recursive=True)]
            for c in p.net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN
        ]
    finally:
        viz.close()
    assert listening and all(addr.ip == "127.0.0.1" for addr in listening), listening


def test_the_reported_weight_is_the_kernels_at_the_solution() -> None:
    from factors import RobustKernel, huber_weight, kernel_weight

    assert kernel_weight(RobustKernel.HUBER, 0.3, 0.1, 1.5) == pytest.approx(0.5)
    assert kernel_weight(RobustKernel.HUBER, 0.3, 0.1, 1.5) == huber_weight(0.3, 0.1, 1.5)
    assert kernel_weight(RobustKernel.CAUCHY, 0.3, 0.1, 1.5) == pytest.approx(1 / (1 + 2**2))
    assert kernel_weight(RobustKernel.NONE, 30.0, 0.1, 1.5) == 1.0


def test_ellipsoid_axes_rebuild_the_covariance() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    halves, quats = style.ellipsoid_axes(np.array([cov, np.diag([4.0, 1.0, 0.25])]))
    rot = Rotation.from_quat(quats[0]).as_matrix()
    sigmas = halves[0] / style.SIGMA_SCALE
    np.testing.assert_allclose(rot @ np.diag(sigmas**2) @ rot.T, cov, atol=1e-9)
    np.testing.assert_allclose(sorted(halves[1]), [1.0, 2.0, 4.0])
