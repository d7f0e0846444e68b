"""The writers beyond track and smooth follow the output-folder rules of issue 22 (`fgloc
floors`, the Locate3D network, the emulator, plan, virtual, snapshot, import): fgloc removes
or replaces only what its manifest lists, refuses a user's file at one of its output names and
an input it would overwrite (exit 2, one line), and holds the folder's lock; and the live
options and a replay's capture are checked like every other value."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from fgloc.io.folder import read_manifest
from fgloc.io.live.capture import CaptureWriter
from fgloc.io.names import LOCK_NAME
from tests.helpers import one_line_error as _one_line_error
from tests.helpers import run_main as _main

ROOT = Path(__file__).resolve().parents[1]
HOLDER = (
    "import sys; from pathlib import Path; from fgloc.io.folder import OutputFolder\n"
    "OutputFolder(Path(sys.argv[1])).open([]); print('ready', flush=True)\n"
    "sys.stdin.read()\n"
)


@contextmanager
def _held(folder: Path) -> Iterator[None]:
    """`folder` locked by another process for the block (it said so before the block)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-c", HOLDER, str(folder)]
    holder = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == b"ready\n"
        yield
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` and its bytes (the lock's pid left out)."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != LOCK_NAME
    }


@pytest.mark.parametrize("option", ["--duration-s", "--until-idle-s"])
@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "0", "-1", "1e300", "abc"])
def test_live_durations_are_finite_seconds_above_zero(
    option: str,
    value: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["track", "loop://", "--out", str(tmp_path / "run"), option, value]
    assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, f"Invalid value for '{option}'")
    assert not (tmp_path / "run").exists()  # refused before any work


@pytest.mark.parametrize(
    ("config", "words"),
    [
        ("online: {lag_sec: 5}\n", ["online.lag_sec: unknown key", "lag_s"]),
        ("online: {lag_s: .nan}\n", ["online.lag_s"]),
        ("online: [\n", ["not valid YAML"]),
        ("- a list\n", ["not a mapping"]),
        (None, ["missing"]),
    ],
)
def test_a_replayed_capture_with_an_invalid_config_is_one_line(
    config: str | None,
    words: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    header = {"index": 0, "source": "loop://", "protocol": "jsonl", "mapping": {}}
    if config is not None:
        header["config"] = config
    capture = tmp_path / "capture.0.fgcap"
    CaptureWriter(capture, header).close()
    assert _main(["replay", str(capture), "--out", str(tmp_path / "again")], monkeypatch) == 2
    _one_line_error(capsys, str(capture), "config", *words)


# --- fgloc floors ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from fgloc.sim.sweep import SweepScenario, simulate_sweep, write_sweep

    folder = tmp_path_factory.mktemp("sweep")
    write_sweep(simulate_sweep(SweepScenario(seed=1, duration_s=20)), folder)
    return folder


def _floors(sweep: Path, out: Path, *more: str, log: Path | None = None) -> list[str]:
    log = log or sweep / "log.jsonl"
    return [
        "floors",
        str(log),
        "--building",
        str(sweep / "building.json"),
        "--out",
        str(out),
        *more,
    ]


def test_floors_lists_what_it_writes_and_replaces_only_that(
    sweep: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "notes.txt").write_text("mine\n")
    assert _main(_floors(sweep, tmp_path, "--no-track"), monkeypatch) == 0
    assert read_manifest(tmp_path) == {"heights.jsonl": "floors", "floors.json": "floors"}
    first = _tree(tmp_path)
    assert _main(_floors(sweep, tmp_path, "--no-track"), monkeypatch) == 0
    assert _tree(tmp_path) == first  # the same files, its own replaced, the user's kept


@pytest.mark.parametrize(
    ("name", "more"),
    [
        ("heights.jsonl", ["--no-track"]),
        ("floors.json", ["--no-track"]),
        ("estimates.jsonl", []),
        ("tum", []),
    ],
)
def test_floors_refuses_a_user_s_file_at_its_output_names(
    name: str,
    more: list[str],
    sweep: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    mine = tmp_path / name
    if name == "tum":
        mine.mkdir()
        (mine / "a.tum").write_text("mine\n")
    else:
        mine.write_text("mine\n")
    before = _tree(tmp_path)
    assert _main(_floors(sweep, tmp_path, *more), monkeypatch) == 2
    _one_line_error(capsys, "was not written by fgloc")
    assert {k: v for k, v in _tree(tmp_path).items() if not k.startswith(".")} == before


def test_floors_refuses_an_input_it_would_overwrite(
    sweep: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _main(_floors(sweep, tmp_path, "--no-track"), monkeypatch) == 0
    log = tmp_path / "heights.jsonl"  # fgloc's own file, now given as the log
    kept = log.read_bytes()
    assert _main(_floors(sweep, tmp_path, "--no-track", log=log), monkeypatch) == 2
    _one_line_error(capsys, str(log), "where this run writes")
    assert log.read_bytes() == kept


def test_floors_on_a_held_folder_says_so(
    sweep: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with _held(tmp_path):
        assert _main(_floors(sweep, tmp_path), monkeypatch) == 2
    _one_line_error(capsys, "in use by another fgloc run")
    assert not (tmp_path / "heights.jsonl").exists()


# --- fgloc simulate locate3d, fgloc network ----------------------------------------------------


@pytest.fixture(scope="module")
def peers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from fgloc.io.logformat import write_log
    from fgloc.sim.locate3d import small_scenario

    path = tmp_path_factory.mktemp("peers") / "log.jsonl"
    write_log(path, small_scenario(1, epochs=2).records)
    return path


def test_simulate_locate3d_replaces_only_its_own_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "truth.jsonl").write_text("mine\n")
    argv = ["simulate", "locate3d", "--out", str(tmp_path), "--epochs", "2"]
    assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, str(tmp_path / "truth.jsonl"), "not written by fgloc")
    assert (tmp_path / "truth.jsonl").read_text() == "mine\n"
    (tmp_path / "truth.jsonl").unlink()
    (tmp_path / "notes.txt").write_text("mine\n")
    assert _main(argv, monkeypatch) == 0
    assert _main(argv, monkeypatch) == 0
    assert read_manifest(tmp_path) == {"log.jsonl": "simulation", "truth.jsonl": "simulation"}
    assert (tmp_path / "notes.txt").read_text() == "mine\n"


def test_network_lists_its_outputs_and_keeps_the_simulation_beside_them(
    peers: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "log.jsonl"
    log.write_bytes(peers.read_bytes())
    for _ in range(2):
        assert _main(["network", str(log), "--out", str(tmp_path)], monkeypatch) == 0
    assert read_manifest(tmp_path) == {"estimates.jsonl": "estimates", "status.json": "estimates"}
    assert log.read_bytes() == peers.read_bytes()
    assert not (tmp_path / "tum").exists()


@pytest.mark.parametrize("name", ["estimates.jsonl", "status.json"])
def test_network_refuses_a_user_s_file_and_an_input_at_its_output_names(
    name: str,
    peers: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / name).write_text("mine\n")
    assert _main(["network", str(peers), "--out", str(tmp_path)], monkeypatch) == 2
    _one_line_error(capsys, str(tmp_path / name), "not written by fgloc")
    assert (tmp_path / name).read_text() == "mine\n"
    (tmp_path / name).write_bytes(peers.read_bytes())  # the log itself, at an output name
    given = tmp_path / name
    assert _main(["network", str(given), "--out", str(tmp_path)], monkeypatch) == 2
    _one_line_error(capsys, str(given), "where this run writes")
    assert given.read_bytes() == peers.read_bytes()


def test_network_on_a_held_folder_says_so(
    peers: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with _held(tmp_path):
        assert _main(["network", str(peers), "--out", str(tmp_path)], monkeypatch) == 2
        with _held(tmp_path / "sim"):
            argv = ["simulate", "locate3d", "--out", str(tmp_path / "sim"), "--epochs", "1"]
            assert _main(argv, monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("in use by another fgloc run" in line for line in err), err
    assert not (tmp_path / "estimates.jsonl").exists()


# --- fgloc emulate -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["truth.jsonl", "mapping.yaml", "dev-uav", "dev-uav.new"])
def test_the_emulator_refuses_a_user_s_file_where_it_writes(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / name).write_text("mine\n")
    argv = ["emulate", "trackio", "--protocol", "dwm1001-shell", "--pty", "--devices", "uav"]
    argv += ["--duration", "2", "--info", str(tmp_path / "info.json")]
    assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, str(tmp_path / name), "not written by fgloc")
    assert (tmp_path / name).read_text() == "mine\n"
    assert not (tmp_path / "info.json").exists()


def test_the_emulator_on_a_held_folder_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["emulate", "trackio", "--pty", "--duration", "2", "--info", str(tmp_path / "i.json")]
    with _held(tmp_path):
        assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, "in use by another fgloc run")
    assert not (tmp_path / "truth.jsonl").exists()


def test_the_emulator_s_pty_link_replaces_and_removes_only_its_own_link(tmp_path: Path) -> None:
    from fgloc.core.errors import OutputError
    from fgloc.sim.emulator import _remove_own_link, _Transport

    other = tmp_path / "elsewhere"
    other.write_text("mine\n")
    link = tmp_path / "link"
    link.symlink_to(other)
    _remove_own_link(link, "/dev/pts/999")  # a link, but not to what the emulator made
    assert link.is_symlink()
    _remove_own_link(other)  # a file: never removed
    assert other.read_text() == "mine\n"
    odd = _Transport("pty", "../../a/b", tmp_path, None)
    assert Path(odd.spec).parent == tmp_path  # a node ID is one plain name in the folder
    (tmp_path / Path(odd.spec).name).write_text("mine\n")
    with pytest.raises(OutputError, match="not the emulator's link"):
        odd.plug()
    odd.unplug()
    assert (tmp_path / Path(odd.spec).name).read_text() == "mine\n"
    tr = _Transport("pty", "uav", tmp_path, None)
    tr.plug()
    assert Path(tr.spec).is_symlink()
    tr.unplug()
    assert not os.path.lexists(tr.spec) and other.read_text() == "mine\n"


# --- fgloc import plaza: the committed data sets -----------------------------------------------


@pytest.mark.parametrize("name", ["plaza1", "plaza2"])
def test_the_documented_import_reruns_in_the_committed_folder_byte_for_byte(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`fgloc import plaza plaza1 --out datasets/plaza/plaza1` (datasets/plaza/README.md):
    the folder's manifest is the one a fresh import writes, so the rerun is not refused, and
    the gzip header holds no time, so it writes the very bytes committed."""
    from fgloc.io.names import MANIFEST_NAME
    from fgloc.io.plaza import gtsam_data_dir

    if not (gtsam_data_dir() / "Plaza1_DR.txt").is_file():
        pytest.skip("gtsam ships without Data/")
    committed = ROOT / "datasets" / "plaza" / name
    fresh, again = tmp_path / "fresh", tmp_path / "again"
    assert _main(["import", "plaza", name, "--out", str(fresh)], monkeypatch) == 0
    assert (fresh / MANIFEST_NAME).read_bytes() == (committed / MANIFEST_NAME).read_bytes()
    again.mkdir()
    for path in committed.iterdir():
        (again / path.name).write_bytes(path.read_bytes())
    assert _main(["import", "plaza", name, "--out", str(again)], monkeypatch) == 0
    assert _tree(again) == _tree(committed) == _tree(fresh)


# --- single files the user names: plan edges --out, plan anchors --png, snapshot --out, -------
# --- --rerun-file ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def candidates(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from fgloc.io.logformat import write_log
    from fgloc.sim.locate3d import network_scenario

    sc = network_scenario("medium", 1, "typical")
    path = tmp_path_factory.mktemp("cands") / "candidates.jsonl"
    write_log(path, [*sc.records([])[: len(sc.anchors)], *sc.candidates()[:3000]])
    return path


def test_plan_edges_replaces_its_own_file_and_refuses_a_user_s_or_its_input(
    candidates: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "plan.jsonl"
    for _ in range(2):  # the second run replaces the first's file
        assert _main(["plan", "edges", str(candidates), "--out", str(out)], monkeypatch) == 0
    assert read_manifest(tmp_path) == {"plan.jsonl": "file plan.jsonl"}
    mine = tmp_path / "mine.jsonl"
    mine.write_text("mine\n")
    assert _main(["plan", "edges", str(candidates), "--out", str(mine)], monkeypatch) == 2
    _one_line_error(capsys, str(mine), "not written by fgloc")
    assert mine.read_text() == "mine\n"
    kept = candidates.read_bytes()
    assert _main(["plan", "edges", str(candidates), "--out", str(candidates)], monkeypatch) == 2
    _one_line_error(capsys, str(candidates))
    assert candidates.read_bytes() == kept
    argv = ["plan", "edges", str(candidates), "--out", str(tmp_path / "no" / "p.jsonl")]
    assert _main(argv, monkeypatch) == 5
    _one_line_error(capsys, "no folder")


def test_plan_anchors_png_refuses_a_user_s_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "map.png"
    png.write_text("mine\n")
    argv = ["plan", "anchors", "--space", "atrium", "--cell-m", "2", "--png", str(png)]
    assert _main(argv, monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(png) in err[0] and "not written by fgloc" in err[0], err
    assert png.read_text() == "mine\n"


def test_snapshot_refuses_a_user_s_png_and_its_recording_before_opening_a_viewer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = tmp_path / "recording.rrd"
    recording.write_bytes(b"not really a recording")
    png = tmp_path / "view.png"
    png.write_text("mine\n")
    for out in (png, recording):
        argv = ["snapshot", str(recording), "--at", "1", "--out", str(out)]
        assert _main(argv, monkeypatch) == 2
        _one_line_error(capsys, str(out))
    assert png.read_text() == "mine\n"
    assert recording.read_bytes() == b"not really a recording"


def test_a_rerun_file_the_user_names_is_not_overwritten(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from fgloc.io.logformat import write_log
    from fgloc.sim.trackio import TrackioScenario, simulate_trackio

    log = tmp_path / "log.jsonl"
    write_log(log, simulate_trackio(TrackioScenario(seed=1, duration_s=4)).records)
    mine = tmp_path / "mine.rrd"
    mine.write_text("mine\n")
    argv = ["track", str(log), "--out", str(tmp_path / "run"), "--rerun", "save"]
    assert _main([*argv, "--rerun-file", str(mine)], monkeypatch) == 2
    _one_line_error(capsys, str(mine), "not written by fgloc")
    assert mine.read_text() == "mine\n"
