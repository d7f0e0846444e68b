"""A run streaming its rounds to a headless Rerun viewer it connects to (software Vulkan),
and a viewer that goes away mid-run. The log is the demo's testbed (`fgloc demo`'s scenario),
simulated here for the seconds a test needs; the demo's recording is `test_render`'s.

No renderer (no Vulkan driver: `.ci/system-packages` installs one) fails the test with
the viewer's reason; it is never skipped.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fgloc.io.logformat import write_log
from fgloc.sim.trackio import TrackioScenario, simulate_trackio
from fgloc.viz.snapshot import HeadlessViewer
from tests import pixels
from tests.pixels import VIEWER_SIZE, WORLD

LOG_S = 30.0  # the demo's first 30 s: its nodes are all estimated from the sixth second on


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first LOG_S seconds of the demo's testbed (seed 1, its ranging as `fgloc demo`)."""
    path = tmp_path_factory.mktemp("demo") / "log.jsonl"
    write_log(path, simulate_trackio(TrackioScenario(seed=1, duration_s=LOG_S)).records)
    return path


def test_a_run_streams_to_a_viewer_it_connects_to(log: Path, tmp_path: Path) -> None:
    """`fgloc track --rerun connect`: the rounds arrive as they are solved, and the view
    shows the nodes."""
    with HeadlessViewer(size=VIEWER_SIZE) as live:
        run = subprocess.run(
            [sys.executable, "-m", "fgloc", "track", str(log), "--out", str(tmp_path / "o"),
             "--rerun", "connect", "--rerun-url", live.url],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert run.returncode == 0 and "rerun" not in run.stderr, run.stderr
        timeline = live.wait_for_recording()
        assert timeline.end_s > LOG_S - 5.0
        live.narrow(WORLD, ["/world/nodes/**"], grid=False)
        live.seek(timeline.name, LOG_S - 5.0)
        assert len(pixels.blobs(pixels.rgb(live.screenshot(WORLD)))) >= 5


def test_a_viewer_that_goes_away_mid_run_is_one_line_and_the_run_goes_on(
    log: Path, tmp_path: Path
) -> None:
    out = tmp_path / "o"
    with HeadlessViewer(size=VIEWER_SIZE) as live:
        run = subprocess.Popen(
            [sys.executable, "-m", "fgloc", "track", str(log), "--out", str(out),
             "--rerun", "connect", "--rerun-url", live.url],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        live.wait_for_recording()
    _, stderr = run.communicate(timeout=300)  # the viewer stopped with the `with`
    assert run.returncode == 0, stderr
    assert [ln for ln in stderr.splitlines() if ln.startswith("fgloc")] == [
        ln for ln in stderr.splitlines() if "the view is gone" in ln
    ]
    assert sum("the view is gone" in ln for ln in stderr.splitlines()) <= 1
    estimates = (out / "estimates.jsonl").read_text().splitlines()
    assert json.loads(estimates[-1])["t"] > LOG_S - 5.0  # it tracked to the end of the log
