"""Never crash, never lose work: gaps, clock jumps, interruptions, outputs, degenerate anchors.

Each test reproduces one failure found by trying to break fgloc as a hostile user or an
unlucky operator would (see the reliability issue), and keeps it fixed.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgloc.core.config import load_config
from fgloc.core.records import Altitude, Anchor, Estimate, Fix, Range, Record, record_time
from fgloc.estimator.geometry import anchor_geometry
from fgloc.eval.metrics import evaluate
from fgloc.io.logformat import ReadReport, read_log, write_log
from fgloc.io.outputs import RunOutputs, tum_file_name
from fgloc.pipeline.loop import run_online
from fgloc.sim.trackio import write_simulation
from tests.helpers import anchors_square, simulated_testbed, static_ranges

FGLOC = [sys.executable, "-m", "fgloc"]


def _shifted(records: list[Record], after_t: float, by_s: float) -> list[Record]:
    out: list[Record] = []
    for r in records:
        t = record_time(r)
        out.append(replace(r, t=t + by_s) if t is not None and t >= after_t else r)  # type: ignore[type-var]
    return out


def _hop1_error_after(records: list[Record], truth: list, t_from: float) -> dict[str, float]:
    summary = run_online(records, load_config(), ReadReport(), keep_estimates=True)
    late = [e for e in summary.estimates if e.t >= t_from]
    stats = evaluate(late, truth, (t_from, max(r.t for r in truth))).by_group()
    return {g: stats[g].h_median for g in ("hop1-static", "hop1-walking")}


def test_a_gap_longer_than_the_lag_is_bridged_and_tracking_goes_on() -> None:
    sim = simulated_testbed(seed=1, duration_s=40.0)
    t0 = sim.scenario.t0_s
    kept = [r for r in sim.records if not (t0 + 15.0 <= (record_time(r) or -1.0) < t0 + 20.0)]
    errors = _hop1_error_after(kept, sim.truth, t0 + 25.0)
    # measured at 7f2be95: 0.27 / 0.35 m after the gap (0.45 / 0.55 m on the unbroken log;
    # at c350588 0.50 / 0.62 after it): between commits these move by 0.25 m either way
    assert errors["hop1-static"] < 0.8 and errors["hop1-walking"] < 0.8


def test_a_two_hour_pause_of_the_logger_retires_the_nodes_and_they_re_enter() -> None:
    """After the pause the nodes enter again from nothing and track (a run started afresh at
    the same moment of the walk measured 0.46 / 0.51 m, at the commit that wrote this test)."""
    sim = simulated_testbed(seed=1, duration_s=60.0)
    t0 = sim.scenario.t0_s
    records = _shifted(list(sim.records), t0 + 20.0, 7200.0)
    truth = _shifted(list(sim.truth), t0 + 20.0, 7200.0)
    paused = _hop1_error_after(records, truth, t0 + 7200.0 + 40.0)  # type: ignore[arg-type]
    # measured at 7f2be95: 0.20 / 0.22 m (0.37 / 0.40 m when the test was written)
    assert paused["hop1-static"] < 0.8 and paused["hop1-walking"] < 0.8


def test_tum_file_names_cannot_collide() -> None:
    assert tum_file_name("a/b") != tum_file_name("a_b")
    assert "/" not in tum_file_name("../../etc/passwd")
    assert not tum_file_name("..").startswith(".")
    assert len(tum_file_name("x" * 5000).encode()) < 255


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=1, max_size=40), st.text(min_size=1, max_size=40))
def test_tum_file_names_are_injective_and_safe(a: str, b: str) -> None:
    name = tum_file_name(a)
    assert "/" not in name and "\x00" not in name and not name.startswith(".")
    if a != b:
        assert name != tum_file_name(b)


def test_online_run_keeps_no_estimates_in_memory_unless_asked(tmp_path: Path) -> None:
    sim = simulated_testbed(seed=3, duration_s=15.0)
    summary = run_online(sim.records, load_config(), ReadReport(), tmp_path / "run")
    assert summary.estimates == []
    assert summary.n_estimates > 300
    written, report = read_log(tmp_path / "run" / "estimates.jsonl", strict=True)
    assert len(written) == summary.n_estimates and report.bad == 0


def _node_log(anchors: list[Anchor], extra: list[Record] = ()) -> list[Record]:  # type: ignore[assignment]
    times = np.arange(0.0, 20.0, 0.2)
    return [*anchors, *static_ranges("tag", (6.0, 7.0, 1.0), anchors, times), *extra]


def _run(records: list[Record]) -> tuple[dict, list[str]]:
    summary = run_online(records, load_config(), ReadReport())
    return summary.counts, summary.warnings


def test_a_fix_or_an_altitude_for_an_anchor_is_counted_not_a_crash() -> None:
    anchors = anchors_square()
    extra: list[Record] = [Altitude(5.0, "a0", 1.0), Fix(6.0, "a1", (1.0, 2.0, 3.0), 2.0)]
    counts, _ = _run(_node_log(anchors, extra))
    assert counts["unused: altitude of an anchor"] == 1
    assert counts["unused: fix of an anchor"] == 1


def test_an_anchor_redefined_far_away_is_counted_and_the_first_kept() -> None:
    anchors = anchors_square()
    moved = Anchor("a2", (120.0, 20.0, 1.4))
    counts, warnings = _run([*_node_log(anchors), moved, anchors[0]])
    assert counts["anchor records conflicting (first definition kept)"] == 1
    assert counts["anchor records repeated"] == 1
    assert any("'a2' redefined" in w for w in warnings)


def test_a_node_whose_anchor_record_comes_mid_log_becomes_that_anchor() -> None:
    anchors = anchors_square()
    late = Anchor("tag", (6.0, 7.0, 1.0))
    records = _node_log(anchors)
    summary = run_online(
        [*records, late, *static_ranges("tag", (6, 7, 1), anchors, np.arange(20.0, 22.0, 0.5))],
        load_config(),
        ReadReport(),
        keep_estimates=True,
    )
    assert summary.counts["nodes that became anchors mid-log"] == 1
    assert {s.node_id: s.state for s in summary.status}["tag"] == "anchor"
    assert max(e.t for e in summary.estimates if e.id == "tag") < 20.0


@pytest.mark.parametrize(
    ("positions", "kind"),
    [
        ([(0, 0, 0)] * 4, "coincident"),
        ([(0, 0, 0), (5, 0, 0), (10, 0, 0), (15, 0, 0)], "colinear"),
        ([(0, 0, 0), (9, 0, 0), (9, 9, 0), (0, 9, 0)], "coplanar"),
        ([(0, 0, 0), (9, 0, 0), (9, 9, 3), (0, 9, 0)], "3-D"),
    ],
)
def test_anchor_geometry_is_classified(positions: list, kind: str) -> None:
    geo = anchor_geometry({str(i): np.array(p, float) for i, p in enumerate(positions)}, 0.1)
    assert geo.kind == kind
    assert (geo.warning() is None) == (kind == "3-D")


def test_colinear_anchors_warn_at_start() -> None:
    line = [Anchor(f"a{i}", (5.0 * i, 0.0, 0.0)) for i in range(4)]
    _, warnings = _run(_node_log(line))
    assert any("lie on one line" in w for w in warnings)


def _tag_outcome(records: list[Record]) -> tuple[list, object]:
    summary = run_online(records, load_config(), ReadReport(), keep_estimates=True)
    status = {s.node_id: s for s in summary.status}["tag"]
    return [e for e in summary.estimates if e.id == "tag"], status


def test_colinear_anchors_leave_the_node_pending_with_the_direction_it_cannot_resolve() -> None:
    line = [Anchor(f"a{i}", (5.0 * i, 0.0, 0.0)) for i in range(4)]
    estimates, status = _tag_outcome(_node_log(line))
    assert estimates == []
    assert status.state == "pending" and "undetermined" in status.reason
    # the node may turn about the line (x): the open direction is across it
    assert abs(status.undetermined[0]) < 0.1
    assert status.undetermined_sigma_m > 10.0


def test_coincident_anchors_leave_the_node_pending_and_say_why() -> None:
    point = [Anchor(f"a{i}", (3.0, 4.0, 1.0)) for i in range(4)]
    estimates, status = _tag_outcome(_node_log(point))
    assert estimates == []
    assert status.state == "pending" and status.undetermined is not None


@pytest.mark.parametrize("distance_m", [5.0, 15.0, 30.0])
def test_a_tag_ranging_a_2_m_cluster_of_anchors_enters_within_seconds(
    distance_m: float,
) -> None:
    """Four anchors on a vehicle, 2 m apart; 10 Hz sequential ranging, no fix, no height."""
    cluster = [
        Anchor("v0", (0.0, 0.0, 1.0)),
        Anchor("v1", (1.8, 0.2, 1.5)),
        Anchor("v2", (0.3, 1.6, 0.9)),
        Anchor("v3", (1.5, 1.4, 1.9)),
    ]
    world_tag = np.array([0.8 * distance_m, 0.6 * distance_m, 1.2])
    rng = np.random.default_rng(5)
    ranges: list[Record] = []
    for i in range(100):
        a = cluster[i % 4]
        d = float(np.linalg.norm(world_tag - np.array(a.xyz)))
        ranges.append(Range(100.0 + 0.1 * i, "tag", a.id, d + rng.normal(0.0, 0.1), 0.1))
    estimates, status = _tag_outcome([*cluster, *ranges])
    assert status.state == "tracking"
    # measured: enters 0.4, 1.9 and 4.4 s after its first range (the 95 % region of its
    # fit must be linear in the ranges; at 30 m from a 2 m cluster that takes seconds)
    measured_s = {5.0: 0.4, 15.0: 1.9, 30.0: 4.4}[distance_m]
    assert estimates[0].t - 100.0 < 1.5 * measured_s
    last = estimates[-1]
    err = np.asarray(last.xyz) - world_tag
    # measured 0.09, 0.27, 0.18 m; each inside its own 3-sigma box
    assert np.all(np.abs(err) < 3.0 * np.sqrt(np.diag(np.asarray(last.cov))))
    assert np.linalg.norm(err[:2]) < 0.5


# -- the command line: outputs, interruption, exit codes ------------------------------------


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log long enough that `track` and `smooth` take several seconds."""
    sim = simulated_testbed(seed=4, duration_s=90.0)
    log_path, _ = write_simulation(sim, tmp_path_factory.mktemp("long"))
    return log_path


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*FGLOC, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for(path: Path, timeout_s: float = 60.0, lines: int = 0) -> None:
    """Until `path` exists and holds at least `lines` whole lines (the run's own output
    shows how far it got: no guess of how long that takes)."""
    deadline = time.monotonic() + timeout_s
    while not path.exists() or _whole_lines(path) < lines:
        assert time.monotonic() < deadline, f"{path} never had {lines} lines"
        time.sleep(0.05)


def _whole_lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def _wait_for_line(proc: subprocess.Popen[str], start: str, timeout_s: float = 120.0) -> str:
    """The first line of the child's stderr that starts with `start` (its ready line)."""
    found: queue.Queue[str] = queue.Queue()
    seen: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            seen.append(line)
            if line.startswith(start):
                found.put(line)
                return

    threading.Thread(target=read, daemon=True).start()
    try:
        line = found.get(timeout=timeout_s)
    except queue.Empty:
        raise AssertionError(f"no line starting {start!r} in {timeout_s} s: {seen}") from None
    return line


def _assert_outputs_readable(out: Path) -> int:
    estimates, report = read_log(out / "estimates.jsonl", strict=True)
    assert report.bad == 0
    for tum in (out / "tum").glob("*.tum"):
        for line in tum.read_text().splitlines():
            assert len([float(v) for v in line.split()]) == 8
    json.loads((out / "status.json").read_text())
    return len(estimates)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_track_stopped_by_a_signal_flushes_and_says_so(
    long_log: Path, tmp_path: Path, sig: int, code: int
) -> None:
    out = tmp_path / "run"
    proc = _start(["track", str(long_log), "--out", str(out)])
    _wait_for(out / "estimates.jsonl", lines=50)  # it is tracking: rounds are written
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert len(err.strip().splitlines()) == 1 and "results so far" in err
    assert _assert_outputs_readable(out) > 0
    assert json.loads((out / "status.json").read_text())["run"]["state"] == "interrupted"


def test_track_killed_at_any_moment_leaves_readable_outputs(long_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start(["track", str(long_log), "--out", str(out)])
    _wait_for(out / "estimates.jsonl", lines=50)
    proc.kill()
    proc.communicate(timeout=30)
    assert _assert_outputs_readable(out) > 0


def test_smooth_interrupted_writes_what_it_smoothed(long_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start(["smooth", str(long_log), "--out", str(out)])
    # off a terminal, progress is plain lines: the first says a tenth of the log is smoothed
    _wait_for_line(proc, "smoothing: ")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert _assert_outputs_readable(out) > 0
    assert json.loads((out / "status.json").read_text())["run"]["state"] == "interrupted"


def test_stale_outputs_of_an_earlier_run_are_cleared(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    write_log(log, _node_log(anchors_square()))
    out = tmp_path / "run"
    earlier = RunOutputs(out, "")  # an earlier run's outputs: fgloc's, so listed as such
    earlier.write([Estimate(0.0, "ghost", (0.0, 0.0, 0.0))])
    earlier.close({})
    (out / "notes.txt").write_text("mine")
    done = subprocess.run([*FGLOC, "track", str(log), "--out", str(out)], capture_output=True)
    assert done.returncode == 0, done.stderr
    assert not (out / "tum" / "ghost.tum").exists()
    assert all(e.id == "tag" for e in read_log(out / "estimates.jsonl")[0])  # type: ignore[union-attr]
    assert (out / "notes.txt").read_text() == "mine"


def test_files_at_output_names_that_fgloc_did_not_write_are_refused(tmp_path: Path) -> None:
    """Issue 22: these used to be deleted as stale outputs; without a manifest that lists
    them they are the user's, so the run refuses (exit 2, one line) and leaves them."""
    log = tmp_path / "log.jsonl"
    write_log(log, _node_log(anchors_square()))
    out = tmp_path / "run"
    (out / "tum").mkdir(parents=True)
    (out / "tum" / "ghost.tum").write_text("1 2 3 4 0 0 0 1\n")
    (out / "estimates.jsonl").write_text('{"type":"estimate","t":0,"id":"ghost","xyz":[0,0,0]}\n')
    done = subprocess.run([*FGLOC, "track", str(log), "--out", str(out)], capture_output=True)
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
    assert (out / "tum" / "ghost.tum").read_text() == "1 2 3 4 0 0 0 1\n"
    assert "ghost" in (out / "estimates.jsonl").read_text()


def test_an_output_folder_that_cannot_be_created_is_one_line_and_exit_5(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    write_log(log, _node_log(anchors_square()))
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    done = subprocess.run(
        [*FGLOC, "track", str(log), "--out", str(blocker / "run")], capture_output=True, text=True
    )
    assert done.returncode == 5
    assert done.stderr.startswith("fgloc: error: cannot use output folder")
    assert "Traceback" not in done.stderr


def test_ranges_of_a_tag_far_from_a_square_still_localise_it() -> None:
    """Sanity of the small log the tests above use: the tag is tracked, near its truth."""
    summary = run_online(
        _node_log(anchors_square()), load_config(), ReadReport(), None, None, (), True
    )
    final = [e for e in summary.estimates if e.id == "tag"][-1]
    assert np.linalg.norm(np.subtract(final.xyz, (6.0, 7.0, 1.0))) < 0.3


def test_rerun_serve_uses_the_installed_rerun_a_free_port_and_stops_with_close() -> None:
    from fgloc.viz.rerun_viz import RerunTarget, RerunVisualiser, _rerun_executable

    assert Path(_rerun_executable()).is_relative_to(sys.prefix)  # the one installed here
    viz = RerunVisualiser(RerunTarget("serve", port=0))
    server = viz._server
    assert server is not None and server.poll() is None
    viz.close()
    assert server.poll() is not None
    viz.close()  # idempotent


def test_a_reservoir_keeps_a_bounded_uniform_sample() -> None:
    from fgloc.core.memory import Reservoir

    sample = Reservoir(size=1000, seed=3)
    for i in range(100_000):
        sample.add(float(i))
    assert len(sample) == 1000 and sample.count == 100_000
    # uniform over the stream: the median of the sample near the stream's (within 5 %)
    assert abs(float(np.median(list(sample))) - 50_000) < 5_000


def test_a_tag_in_the_plane_of_its_anchors_enters_with_its_height_open() -> None:
    """Found by review: coplanar anchors and a tag at their height (a singular height in
    the fit) left the tag pending for good, though its horizontal position is determined."""
    plane = [
        Anchor(f"a{i}", (x, y, 1.0))
        for i, (x, y) in enumerate([(0, 0), (20, 0), (20, 20), (0, 20)])
    ]
    estimates, status = _tag_outcome(
        [*plane, *static_ranges("tag", (6.0, 7.0, 1.0), plane, np.arange(0.0, 20.0, 0.2))]
    )
    assert status.state == "tracking" and status.undetermined is not None
    last = estimates[-1]
    assert np.hypot(last.xyz[0] - 6.0, last.xyz[1] - 7.0) < 0.1
    assert np.sqrt(last.cov[2][2]) > 1.0  # the height is reported as open, not known
