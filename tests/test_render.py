"""The demo recording rendered by Rerun's own viewer, headless (software Vulkan), and its
pictures checked pixel by pixel: at 6 s and 30 s, in the default view, one label box and
one ellipsoid per estimated node (each node's entities shown alone in the same view, the
grid off), truth drawn for every node with truth (at 30 s), and no view of the open tab empty. A run
streaming to a viewer: `test_render_live` (apart, the two files run on two workers).

No renderer (no Vulkan driver: `.ci/system-packages` installs one) fails the test with
the viewer's reason; it is never skipped.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fgloc.viz.snapshot import HeadlessViewer
from fgloc.viz.trackio_view import STALE_S
from tests import pixels
from tests.pixels import VIEWER_SIZE, WORLD

TIMES_S = (6.0, 30.0)  # early (nodes entering) and every node tracked
MIN_COLOURED = 0.001  # a view that shows data has at least this share of coloured pixels
LABEL_HEIGHT_MAX_PX = 40  # one line of label text in its box, and the marker above it
LABEL_CHAR_PX = 12  # the width of a label box: about this per character, and a margin
LABEL_MARGIN_PX = 30


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """`fgloc demo` as a user runs it: its folder (recording, estimates and truth) and what
    it printed; the first 35 s of its 120 (the pictures are at TIMES_S)."""
    out = tmp_path_factory.mktemp("demo")
    done = subprocess.run(
        [sys.executable, "-m", "fgloc", "demo", "--out", str(out), "--duration-s", "35"],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return out, done.stdout


@pytest.fixture(scope="module")
def demo(demo_run: tuple[Path, str]) -> Path:
    return demo_run[0]


@pytest.fixture(scope="module")
def viewer(demo: Path) -> Iterator[HeadlessViewer]:
    with HeadlessViewer(size=VIEWER_SIZE) as v:
        v.open(demo / "recording.rrd")
        yield v


def _ids_at(path: Path, t_s: float, window_s: float) -> set[str]:
    """The nodes with a record in `path` (JSON lines) within `window_s` before `t_s`."""
    ids = set()
    with path.open() as lines:
        for line in lines:
            rec = json.loads(line)
            if t_s - window_s < rec["t"] <= t_s:
                ids.add(rec["id"])
    return ids


def _shot(viewer: HeadlessViewer, contents: list[str], t_s: float):  # type: ignore[no-untyped-def]
    viewer.narrow(WORLD, contents, grid=False)
    viewer.seek("time", t_s)
    return pixels.rgb(viewer.screenshot(WORLD))


@pytest.mark.parametrize("t_s", TIMES_S)
def test_one_label_and_one_ellipsoid_per_estimated_node(
    viewer: HeadlessViewer, demo: Path, t_s: float
) -> None:
    nodes = sorted(_ids_at(demo / "estimates.jsonl", t_s, STALE_S))
    assert len(nodes) >= 5, nodes
    for node_id in nodes:
        marker = pixels.blobs(_shot(viewer, [f"/world/nodes/{node_id}"], t_s))
        assert len(marker) == 1, (node_id, marker)
        assert marker[0].height_px <= LABEL_HEIGHT_MAX_PX, (node_id, marker)
        assert marker[0].width_px <= LABEL_CHAR_PX * len(node_id) + LABEL_MARGIN_PX
        ellipsoid = pixels.blobs(_shot(viewer, [f"/world/nodes/{node_id}/cov"], t_s))
        assert len(ellipsoid) == 1, (node_id, ellipsoid)
    viewer.restore()


@pytest.mark.parametrize("t_s", TIMES_S[-1:])  # truth is drawn from its own file: one time
def test_truth_is_drawn_for_every_node_with_truth(
    viewer: HeadlessViewer, demo: Path, t_s: float
) -> None:
    nodes = sorted(_ids_at(demo / "truth.jsonl", t_s, 1.0))
    assert nodes
    for node_id in nodes:
        truth = _shot(viewer, [f"/world/truth/{node_id}/**"], t_s)
        assert pixels.white_pixels(truth) >= 4, node_id
    viewer.restore()
    viewer.seek("time", t_s)
    world = pixels.rgb(viewer.screenshot(WORLD))
    assert pixels.white_pixels(world) >= 4 * len(nodes)


TABS = {  # the plots' tabs and the views each shows, beside the world and the legend
    "ranges": ("range residual", "robust weight", "ranges flagged"),
    "nodes": ("innovation", "since last measured", "motion noise"),
    "run": ("latency per round",),  # (live links: none in a file run)
}


@pytest.mark.parametrize("t_s", TIMES_S)
def test_no_view_is_empty(viewer: HeadlessViewer, t_s: float) -> None:
    """Every view of the tab that opens draws something; at 30 s, of every tab (the TDoA
    tags' GDOP aside: the demo has no tags)."""
    viewer.restore()
    viewer.seek("time", t_s)
    tabs = TABS if t_s == TIMES_S[-1] else dict(list(TABS.items())[:1])
    for tab, views in tabs.items():
        viewer.show_tab(tab)
        for name in (WORLD, "legend", *views):
            share = pixels.coloured_share(pixels.rgb(viewer.screenshot(name)))
            assert share > MIN_COLOURED, (tab, name, share)
    viewer.show_tab("run")
    empty = pixels.coloured_share(pixels.rgb(viewer.screenshot("TDoA tags")))
    assert empty < MIN_COLOURED / 10, empty  # the check sees an empty plot as empty
    viewer.restore()


def test_ranges_of_the_round_are_drawn(viewer: HeadlessViewer) -> None:
    """The round's ranges alone: lines in the picture (which ranges: `test_rerun_view`)."""
    image = _shot(viewer, ["/world/ranges"], TIMES_S[-1])
    assert pixels.drawn_share(image) > 0.0005
    viewer.restore()


def test_the_recording_is_compact(demo: Path) -> None:
    """`rerun rrd stats` finds no unoptimised chunks in the demo's recording."""
    rerun = Path(sys.executable).with_name("rerun")
    stats = subprocess.run(
        [str(rerun), "rrd", "stats", str(demo / "recording.rrd")],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    printed = stats.stdout + stats.stderr
    assert "effective" in printed
    assert "unoptimized" not in printed, printed[-600:]


def test_snapshot_writes_the_view_at_a_time_and_refuses_one_outside(
    demo: Path, tmp_path: Path
) -> None:
    png = tmp_path / "view.png"
    cli = [sys.executable, "-m", "fgloc", "snapshot", str(demo / "recording.rrd")]
    done = subprocess.run(
        [*cli, "--at", "30", "--out", str(png), "--size", "1280x800"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert pixels.rgb(png.read_bytes()).shape[:2] == (800, 1280)
    outside = subprocess.run(
        [*cli, "--at", "1000", "--out", str(png)], capture_output=True, text=True, timeout=120
    )
    assert outside.returncode == 2 and "outside the recording" in outside.stderr


def test_the_snapshot_the_demo_suggests_works_as_printed(demo_run: tuple[Path, str]) -> None:
    """Its --at-s lies inside the recording (it said 60 s of a 35 s run)."""
    demo, said = demo_run
    (line,) = [s for s in said.splitlines() if s.startswith("a picture of it: fgloc snapshot ")]
    args = line.removeprefix("a picture of it: fgloc ").split()
    done = subprocess.run(
        [sys.executable, "-m", "fgloc", *args], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert (demo / "snapshot.png").is_file()


def test_the_recording_opens_at_its_start_paused(demo: Path) -> None:
    with HeadlessViewer(size=VIEWER_SIZE) as fresh:
        timeline = fresh.open(demo / "recording.rrd")
        assert timeline is not None and fresh.client is not None
        fresh.screenshot()  # painted, so playing would have moved the cursor
        first = fresh.client.get_state().recordings[0]
        time.sleep(1.0)
        later = fresh.client.get_state().recordings[0]
    assert first.current_timeline == later.current_timeline == "time"
    assert first.current_time is not None and later.current_time == first.current_time
    assert first.current_time / 1e9 <= timeline.start_s + 0.5
