"""fgloc never deletes or overwrites what it did not write, and never writes outside --out
(issue 22): the manifest, the refusals, the lock and the injective names."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgloc.core.config import load_config
from fgloc.core.errors import FolderInUseError, OutputError, UnsafeOutputError
from fgloc.core.records import Estimate
from fgloc.io.folder import OutputFolder, read_manifest
from fgloc.io.logformat import write_log
from fgloc.io.names import ESTIMATES, LOCK_NAME, MANIFEST_NAME, OWN_NAMES
from fgloc.io.outputs import RunOutputs, tum_file_name
from fgloc.pipeline.distributed import LogStatus, out_dirs, smooth_logs
from fgloc.sim.trackio import TrackioScenario, simulate_trackio, write_simulation
from tests.helpers import one_line_error as _one_line_error
from tests.helpers import run_main as _main

ROOT = Path(__file__).resolve().parents[1]
HOSTILE = ["", ".", "..", "...", "/", "~", "%", "%7E", "a/b", "a_b", "tum", "TUM", "runs.json"]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("log") / "log.jsonl"
    write_log(path, simulate_trackio(TrackioScenario(seed=1, duration_s=8)).records)
    return path


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` and its bytes (the lock's pid left out)."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != LOCK_NAME
    }


@pytest.mark.parametrize("command", ["smooth", "track"])
def test_an_input_inside_the_tum_folder_is_refused_and_kept(
    command: str,
    log: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    mine = tmp_path / "tum" / "my.jsonl"
    mine.parent.mkdir()
    mine.write_bytes(log.read_bytes())
    argv = [command, str(mine), "--out", str(tmp_path)]
    assert _main([*argv, *(["--no-progress"] if command == "smooth" else [])], monkeypatch) == 2
    _one_line_error(capsys, str(mine), "move it out")
    assert mine.read_bytes() == log.read_bytes()
    assert sorted(os.listdir(tmp_path / "tum")) == ["my.jsonl"]


def test_an_input_inside_a_tum_folder_fgloc_wrote_is_refused(log: Path, tmp_path: Path) -> None:
    RunOutputs(tmp_path, "").close({})
    mine = tmp_path / "tum" / "my.jsonl"
    mine.write_text("mine\n")
    with pytest.raises(UnsafeOutputError, match="inside"):
        RunOutputs(tmp_path, "", inputs=[mine])
    assert mine.read_text() == "mine\n"


@pytest.mark.parametrize("name", ["estimates.jsonl", "status.json", "config.yaml", "tum"])
def test_a_file_of_the_users_at_an_output_name_is_refused_untouched(
    name: str, log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if name == "tum":
        (tmp_path / "tum" / "sub").mkdir(parents=True)
        (tmp_path / "tum" / "sub" / "keep.txt").write_text("mine\n")
    else:
        (tmp_path / name).write_text("mine\n")
    before = _tree(tmp_path)
    assert _main(["track", str(log), "--out", str(tmp_path)], monkeypatch) == 2
    assert _tree(tmp_path) == before
    assert not (tmp_path / LOCK_NAME).exists()  # a refusal leaves not even its lock file


def test_a_config_or_truth_the_run_would_write_is_refused(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _main(["track", str(log), "--out", str(tmp_path)], monkeypatch) == 0
    capsys.readouterr()
    before = _tree(tmp_path)
    argv = ["track", str(log), "--out", str(tmp_path), "--config", str(tmp_path / "config.yaml")]
    assert _main(argv, monkeypatch) == 2
    _one_line_error(capsys, "config.yaml", "where this run writes")
    assert _tree(tmp_path) == before


def test_a_second_run_replaces_only_fgloc_s_own_outputs(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The earlier run's estimates and TUM files go; the user's files under tum/ stay, and
    every TUM file holds one trajectory, not two."""
    assert _main(["track", str(log), "--out", str(tmp_path)], monkeypatch) == 0
    first = (tmp_path / "estimates.jsonl").read_bytes()
    (tmp_path / "tum" / "sub").mkdir()
    (tmp_path / "tum" / "sub" / "keep.txt").write_text("mine\n")
    (tmp_path / "tum" / "notes.md").write_text("mine\n")
    (tmp_path / "mine.txt").write_text("mine\n")
    assert _main(["track", str(log), "--out", str(tmp_path)], monkeypatch) == 0
    assert (tmp_path / "estimates.jsonl").read_bytes() == first
    assert (tmp_path / "tum" / "sub" / "keep.txt").read_text() == "mine\n"
    assert (tmp_path / "tum" / "notes.md").read_text() == "mine\n"
    assert (tmp_path / "mine.txt").read_text() == "mine\n"
    rows = [json.loads(x) for x in first.decode().splitlines()]
    for node in {r["id"] for r in rows}:
        lines = (tmp_path / "tum" / tum_file_name(node)).read_text().splitlines()
        assert len(lines) == sum(r["id"] == node for r in rows)


def test_a_tum_file_of_the_users_in_fgloc_s_tum_folder_is_refused(tmp_path: Path) -> None:
    RunOutputs(tmp_path, "").close({})
    (tmp_path / "tum" / "x.tum").write_text("mine\n")
    with pytest.raises(UnsafeOutputError, match=r"x\.tum"):
        RunOutputs(tmp_path, "")
    assert (tmp_path / "tum" / "x.tum").read_text() == "mine\n"


def test_a_simulated_log_and_its_estimates_share_a_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The demo's layout: `simulate --out D`, then `track D/log.jsonl --out D` (an input
    elsewhere in DIR is allowed), then `simulate --out D` again replaces its own files."""
    sim = simulate_trackio(TrackioScenario(seed=1, duration_s=8))
    write_simulation(sim, tmp_path)
    log_bytes = (tmp_path / "log.jsonl").read_bytes()
    assert _main(["track", str(tmp_path / "log.jsonl"), "--out", str(tmp_path)], monkeypatch) == 0
    assert (tmp_path / "log.jsonl").read_bytes() == log_bytes
    write_simulation(sim, tmp_path)
    assert (tmp_path / "estimates.jsonl").exists()
    assert (tmp_path / "log.jsonl").read_bytes() == log_bytes


def test_a_simulation_refuses_a_users_truth_file(tmp_path: Path) -> None:
    (tmp_path / "truth.jsonl").write_text("mine\n")
    with pytest.raises(UnsafeOutputError, match=r"truth\.jsonl"):
        write_simulation(simulate_trackio(TrackioScenario(seed=1, duration_s=2)), tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["truth.jsonl"]  # not even a lock file left


def test_a_hostile_manifest_never_removes_outside_the_folder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    victim = tmp_path / "victim.txt"
    victim.write_text("mine\n")
    (out / "tum").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "a.tum").write_text("mine\n")
    rows = ["../victim.txt", "/etc/passwd", "tum/../../victim.txt", "tum", "tum/a.tum"]
    text = "".join(json.dumps({"path": r, "group": "estimates"}) + "\n" for r in rows)
    (out / MANIFEST_NAME).write_text(text + '{"path": "torn')
    assert set(read_manifest(out)) == {"tum", "tum/a.tum"}
    (out / "tum").rmdir()
    (out / "tum").symlink_to(tmp_path / "elsewhere")  # a listed folder now leaves DIR
    folder = OutputFolder(out)
    folder.open([ESTIMATES])
    folder.close()
    assert victim.read_text() == "mine\n"
    assert (tmp_path / "elsewhere" / "a.tum").read_text() == "mine\n"


LOG_NAMES = ["...jsonl", "..jsonl.gz", ".jsonl", "runs.json.jsonl", "tum.jsonl", "x.jsonl"]


def _fake_smooth(log: str, out_dir: str, config: object, strict: bool) -> LogStatus:
    """A task that writes what a real one writes, without smoothing."""
    RunOutputs(Path(out_dir), "", inputs=[log]).close({})
    return LogStatus(log, out_dir, "finished")


def test_hostile_log_names_stay_inside_out(tmp_path: Path) -> None:
    """`...jsonl` used to map to OUT/.. (deleting the parent's estimates), and
    `runs.json.jsonl` to OUT/runs.json (an IsADirectoryError)."""
    (tmp_path / "logs").mkdir()
    logs = [tmp_path / "logs" / n for n in LOG_NAMES]
    for p in logs:
        p.write_text("")
    (tmp_path / "estimates.jsonl").write_text("parent's\n")
    out = tmp_path / "out"
    statuses = smooth_logs(logs, out, load_config(), progress=False, task=_fake_smooth)
    assert [s.state for s in statuses] == ["finished"] * len(logs)
    assert (tmp_path / "estimates.jsonl").read_text() == "parent's\n"
    dirs = {Path(s.out_dir) for s in statuses}
    assert len(dirs) == len(logs) and all(d.parent == out.resolve() for d in dirs)
    assert json.loads((out / "runs.json").read_text())["engine"] == "local"


def test_a_second_many_log_run_removes_fgloc_s_log_folders_only(tmp_path: Path) -> None:
    logs = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    for p in logs:
        p.write_text("")
    out = tmp_path / "out"
    smooth_logs(logs, out, load_config(), progress=False, task=_fake_smooth)
    (out / "b" / "mine.txt").write_text("mine\n")
    smooth_logs(logs[:1], out, load_config(), progress=False, task=_fake_smooth)
    assert sorted(os.listdir(out / "b")) == [MANIFEST_NAME, LOCK_NAME, "mine.txt"]
    assert (out / "a" / "estimates.jsonl").exists()
    with pytest.raises(UnsafeOutputError, match="inside"):
        smooth_logs([out / "b" / "mine.txt"], out, load_config(), task=_fake_smooth)


def test_a_users_folder_at_a_log_folder_s_name_is_refused(tmp_path: Path) -> None:
    (tmp_path / "a.jsonl").write_text("")
    (tmp_path / "out" / "a").mkdir(parents=True)
    with pytest.raises(UnsafeOutputError, match="not written by fgloc"):
        smooth_logs([tmp_path / "a.jsonl"], tmp_path / "out", load_config(), task=_fake_smooth)
    assert os.listdir(tmp_path / "out" / "a") == []


HOLDER = (
    "import sys; from pathlib import Path; from fgloc.io.folder import OutputFolder\n"
    "from fgloc.io.names import ESTIMATES\n"
    "OutputFolder(Path(sys.argv[1])).open([ESTIMATES]); print('ready', flush=True)\n"
    "sys.stdin.read()\n"
)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_a_run_on_a_folder_another_process_holds_refuses_then_goes_once_it_died(
    tmp_path: Path,
) -> None:
    """The lock dies with its process (SIGKILL too): no stale lock to clear by hand."""
    cmd = [sys.executable, "-c", HOLDER, str(tmp_path)]
    holder = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=_env())
    try:
        assert holder.stdout is not None and holder.stdout.readline() == b"ready\n"
        before = _tree(tmp_path)
        in_use = rf"in use by another fgloc run \(pid {holder.pid}\)"
        with pytest.raises(FolderInUseError, match=in_use):
            RunOutputs(tmp_path, "")
        assert _tree(tmp_path) == before
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    RunOutputs(tmp_path, "").close({})


def test_a_second_cli_run_on_a_held_folder_exits_2_touching_nothing(
    log: Path, tmp_path: Path
) -> None:
    held = OutputFolder(tmp_path)
    held.open([ESTIMATES])
    try:
        before = _tree(tmp_path)
        cmd = [sys.executable, "-m", "fgloc", "track", str(log), "--out", str(tmp_path)]
        done = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=120)
    finally:
        held.close()
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"fgloc: error: {tmp_path} is in use by another fgloc run (pid {os.getpid()}): wait "
        "for it to end, or choose another --out"
    ]
    assert _tree(tmp_path) == before


def test_a_long_id_s_shortened_name_is_no_other_id_s_name() -> None:
    """The old rule (180 characters, `~`, a hash) gave the literal ID equal to a long ID's
    shortened name the same TUM file."""
    long_id = "x" * 500
    shortened = tum_file_name(long_id).removesuffix(".tum")
    assert tum_file_name(shortened) != tum_file_name(long_id)
    assert tum_file_name("a~b") == "a%7Eb.tum"


ids = st.lists(
    st.one_of(
        st.sampled_from(HOSTILE),
        st.text(min_size=0, max_size=30),
        st.text(alphabet="x~%./", min_size=150, max_size=400),
    ),
    min_size=1,
    max_size=12,
    unique=True,
)


@settings(max_examples=60, deadline=None)
@given(ids)
def test_every_id_gets_its_own_tum_file_inside_tum(node_ids: list[str]) -> None:
    """Hostile IDs written for real: every file strictly inside DIR/tum, one per ID, each
    holding only that ID's rows."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        outputs = RunOutputs(out, "")
        outputs.write(Estimate(float(i), n, (0.0, 0.0, 0.0)) for i, n in enumerate(node_ids))
        outputs.write(Estimate(99.0 + i, n, (1.0, 0.0, 0.0)) for i, n in enumerate(node_ids))
        outputs.close({})
        tum = (out / "tum").resolve()
        files = [p for p in Path(tmp).rglob("*") if p.is_file()]
        assert all(p.resolve().is_relative_to(out.resolve()) for p in files)
        tums = sorted(p.name for p in tum.iterdir())
        assert len(tums) == len(node_ids)
        for i, n in enumerate(node_ids):
            path = tum / tum_file_name(n)
            assert path.resolve().parent == tum and len(path.name.encode()) < 255
            assert path.read_text().split()[::8] == [f"{float(i):.6f}", f"{99.0 + i:.6f}"]


names = st.text(
    alphabet=st.characters(exclude_characters="/\x00", exclude_categories=["Cs"]), max_size=40
)
log_names = st.lists(
    st.one_of(
        st.sampled_from([*HOSTILE[2:4], *LOG_NAMES, *OWN_NAMES, "estimates.jsonl.jsonl"]),
        names.map(lambda n: n + ".jsonl"),
        names.map(lambda n: n + ".jsonl.gz"),
        st.text(alphabet="x~.", min_size=200, max_size=300),
    ).filter(lambda n: n not in ("", ".", "..")),
    min_size=1,
    max_size=10,
)


@settings(max_examples=200, deadline=None)
@given(log_names, st.lists(st.sampled_from(["p", "q", "..", "tum"]), min_size=10, max_size=10))
def test_every_log_gets_its_own_folder_strictly_inside_out(
    logs: list[str], parents: list[str]
) -> None:
    root = Path("/nonexistent/out")
    paths = [Path("/data") / parent / name for parent, name in zip(parents, logs, strict=False)]
    dirs = out_dirs(paths, root)
    assert len({d.name.lower() for d in dirs}) == len(paths)
    for d in dirs:
        assert d.parent == root and d.name not in ("", ".", "..") and "/" not in d.name
        assert len(d.name.encode()) < 255
        assert d.name.lower() not in {n.lower() for n in OWN_NAMES}
        assert not d.name.startswith(".") and not d.name.lower().startswith("capture.")


def test_a_log_named_like_a_capture_three_times_gets_no_capture_folder() -> None:
    """Found by the property above: the third `capture.*.fgcap` was numbered into
    `capture.%2A.fgcap-2`, a folder that starts as fgloc's captures do."""
    root = Path("/nonexistent/out")
    dirs = out_dirs([Path("/data/p/capture.*.fgcap")] * 3, root)
    assert len({d.name.lower() for d in dirs}) == 3
    assert not any(d.name.lower().startswith("capture.") for d in dirs)


def test_a_live_run_replaces_fgloc_s_captures_and_refuses_a_users(tmp_path: Path) -> None:
    from fgloc.pipeline.live import _clear_outputs

    folder = _clear_outputs(tmp_path, 2)  # what a live run with two sources lists first
    for name in ("capture.0.fgcap", "capture.1.fgcap", "log.jsonl"):
        (tmp_path / name).write_text("fgloc's\n")
    folder.add("log.jsonl", "live-log")
    folder.close()
    _clear_outputs(tmp_path, 1).close()  # a new run: the earlier captures and log go
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == []
    (tmp_path / "capture.3.fgcap").write_text("mine\n")
    with pytest.raises(UnsafeOutputError, match=r"capture\.3\.fgcap"):
        _clear_outputs(tmp_path, 1)
    assert (tmp_path / "capture.3.fgcap").read_text() == "mine\n"


def test_a_replay_into_the_captures_folder_keeps_the_captures(tmp_path: Path) -> None:
    from fgloc.pipeline.live import _clear_outputs

    live = _clear_outputs(tmp_path, 1)
    (tmp_path / "capture.0.fgcap").write_text("frames\n")
    live.close()
    _clear_outputs(tmp_path, 0, [tmp_path / "capture.0.fgcap"]).close()  # what replay does
    assert (tmp_path / "capture.0.fgcap").read_text() == "frames\n"


def test_a_users_recording_is_refused_and_fgloc_s_own_replaced(tmp_path: Path) -> None:
    from fgloc.io import outputs

    (tmp_path / "recording.rrd").write_text("mine\n")
    with pytest.raises(UnsafeOutputError, match=r"recording\.rrd"):
        outputs.claim_recording(tmp_path)
    assert (tmp_path / "recording.rrd").read_text() == "mine\n"
    (tmp_path / "recording.rrd").unlink()
    assert outputs.claim_recording(tmp_path) == tmp_path / "recording.rrd"
    outputs._held.pop().close()  # held until the process ends, in a CLI run
    assert read_manifest(tmp_path) == {"recording.rrd": "recording"}


def test_smoothing_logs_with_hostile_names_through_the_cli(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The issue's cases end to end: `...jsonl` wrote into OUT/.. and `runs.json.jsonl`
    ended in an IsADirectoryError."""
    logs = [tmp_path / "logs" / "...jsonl", tmp_path / "logs" / "runs.json.jsonl"]
    logs[0].parent.mkdir()
    for p in logs:
        p.write_bytes(log.read_bytes())
    out = tmp_path / "out"
    argv = ["smooth", *map(str, logs), "--out", str(out), "--no-progress"]
    assert _main(argv, monkeypatch) == 0
    assert sorted(os.listdir(tmp_path)) == ["logs", "out"]
    runs = json.loads((out / "runs.json").read_text())["logs"]
    assert [Path(r["out_dir"]).name for r in runs] == ["%2E.", "%72uns.json"]
    assert all((Path(r["out_dir"]) / "estimates.jsonl").stat().st_size > 0 for r in runs)


@pytest.mark.parametrize("name", [LOCK_NAME, MANIFEST_NAME, ".status.json.tmp"])
def test_a_planted_link_at_fgloc_s_hidden_names_is_never_written_through(
    name: str, tmp_path: Path
) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("mine\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / name).symlink_to(victim)
    try:  # refused (the lock, the temporary file), or the link replaced (the manifest)
        RunOutputs(out, "").close({})
    except OutputError:
        assert name != MANIFEST_NAME
    assert victim.read_text() == "mine\n"


def test_a_report_document_never_holds_nan() -> None:
    """`status.json` and the other report documents are strict JSON: a non-finite number
    (a diverged solve, a mean of nothing) is written as null."""
    from fgloc.io.outputs import json_document

    text = json_document({"a": math.nan, "b": [1.0, math.inf, {"c": -math.inf}], "d": "x"})
    assert json.loads(text) == {"a": None, "b": [1.0, None, {"c": None}], "d": "x"}
    json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} written"))


def test_live_decoders_take_the_configs_limits() -> None:
    from fgloc.core.config import load_config
    from fgloc.io.live.mapping import Mapping
    from fgloc.io.live.ports import PortSpec
    from fgloc.pipeline.live import _decoders

    cfg = load_config(limits={"max_range_m": 7.0})
    decoders, _ = _decoders(
        [PortSpec("loop://", "loop://", 0, "jsonl")], "jsonl", Mapping(), cfg.limits
    )
    assert decoders[0].ctx.limits.max_range_m == 7.0
