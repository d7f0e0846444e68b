"""Words that say what is wrong (issue 22): each bad input or option value is one line on
stderr and exit code 2, never a traceback; logs come from files, named pipes and stdin;
progress bars only on a terminal."""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

import fgloc
from fgloc.bench.trackio import seed_range
from fgloc.cli.types import counts_from, seeds_from
from fgloc.core.config import EstimatorConfig, config_yaml, load_config
from fgloc.core.errors import ConfigError
from fgloc.core.progress import PlainProgress
from fgloc.sim.trackio import TrackioScenario, simulate_trackio, write_simulation
from tests.helpers import run_main

ROOT = Path(fgloc.__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    log_path, _ = write_simulation(simulate_trackio(TrackioScenario(seed=1, duration_s=8)), out)
    return log_path


def _run_main(
    argv: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> tuple[int, str]:
    """`fgloc ARGV` through the real entry point: its exit code and its stderr."""
    return run_main(argv, monkeypatch), capsys.readouterr().err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _child(args: list[str], **kwargs: Any) -> subprocess.CompletedProcess[bytes]:
    """`fgloc ARGS` in a child process, stdout and stderr pipes (not terminals)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "fgloc", *args],
        env=env,
        capture_output=True,
        timeout=120,
        check=False,
        **kwargs,
    )


# --- sources -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["random-bytes", "plain-text"])
@pytest.mark.parametrize("command", ["track", "smooth"])
def test_a_file_named_gz_that_is_not_gzip_says_so(
    kind: str,
    command: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    text = b'{"type": "anchor", "t": 0, "id": "a", "xyz": [0, 0, 0]}\n'
    data = b"x" + os.urandom(4096) if kind == "random-bytes" else text
    bad = tmp_path / "log.jsonl.gz"
    bad.write_bytes(data)
    code, err = _run_main([command, str(bad), "--out", str(tmp_path / "o")], monkeypatch, capsys)
    line = _one_line(err)
    assert code == 2
    assert "not a gzip file (incorrect header check)" in line and "no anchor" not in line


@pytest.mark.parametrize("command", ["track", "smooth"])
def test_a_directory_is_not_a_log_nor_a_device(
    command: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    folder = tmp_path / "logs"
    folder.mkdir()
    code, err = _run_main([command, str(folder), "--out", str(tmp_path / "o")], monkeypatch, capsys)
    line = _one_line(err)
    assert code == 2 and "is a directory, not a log" in line and "plugged" not in line


@pytest.mark.parametrize("command", ["track", "smooth"])
def test_a_missing_log_is_no_such_file(
    command: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    missing = str(tmp_path / "nope.jsonl")
    code, err = _run_main([command, missing, "--out", str(tmp_path / "o")], monkeypatch, capsys)
    assert code == 2 and "no such file" in _one_line(err)


def test_track_reads_a_named_pipe_and_stdin_as_a_log(
    log: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # the file itself in this process (the same estimates under any hash seed), the pipe and
    # stdin in children, as a shell gives them
    code, err = _run_main(["track", str(log), "--out", str(tmp_path / "file")], monkeypatch, capsys)
    assert code == 0, err
    expected = (tmp_path / "file" / "estimates.jsonl").read_bytes()
    assert expected

    fifo = tmp_path / "log.fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_bytes(log.read_bytes()))
    writer.start()  # blocks until the child opens the pipe
    done = _child(["track", str(fifo), "--out", str(tmp_path / "fifo")])
    writer.join(timeout=60)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "fifo" / "estimates.jsonl").read_bytes() == expected

    with log.open("rb") as stdin:
        done = _child(["track", "-", "--out", str(tmp_path / "stdin")], stdin=stdin)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "stdin" / "estimates.jsonl").read_bytes() == expected


# --- configuration -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("online: {lag_sec: 5}\n", "online.lag_sec: unknown key; did you mean 'lag_s'?"),
        ("onlin:\n  lag_s: 5\n", "onlin: unknown key; did you mean 'online'?"),
        ("motion: {turn_detectr: 'off'}\n", "did you mean 'turn_detector'?"),
        ("online: {lag_s: -1}\n", "online.lag_s: Input should be greater than 0"),
        ("batch: {chunk_s: .inf}\n", "batch.chunk_s: Input should be a finite number"),
        ("- online\n- batch\n", "must be a mapping of sections"),
        ("online: [\n", "is not valid YAML"),
    ],
)
def test_a_config_mistake_is_a_config_error_that_names_it(
    text: str, words: str, tmp_path: Path
) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_binary_config_is_one_line_exit_2(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "config.yaml"
    config.write_bytes(bytes(range(256)) * 4)
    argv = ["track", str(log), "--out", str(tmp_path / "o"), "--config", str(config)]
    code, err = _run_main(argv, monkeypatch, capsys)
    assert code == 2 and "is not a text file" in _one_line(err)


def test_the_configs_fgloc_ships_and_writes_still_validate(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(config_yaml(EstimatorConfig()))  # a run's own config.yaml, given back
    assert load_config(path) == EstimatorConfig()
    for shipped in (  # the README's and the tests' examples
        "online: {engine: tagfilter, workers: 2}\n",
        "online:\n  engine: decoupled\n  workers: 2\n  shard_nodes: 4\n",
        "motion: {turn_detector: innovation}\n",
        "",
    ):
        path.write_text(shipped)
        load_config(path)
    # the benchmarks' and the CLI's overrides
    assert load_config(motion={"turn_detector": "off"}).motion.turn_detector == "off"
    assert load_config(batch={"chunk_s": 10.0, "workers": 2}).batch.workers == 2


# --- command-line values -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["bench", "turns", "--seeds", "abc"], "'abc' is not a whole number"),
        (["bench", "trackio", "--seeds", "5-1"], "runs backwards"),
        (["bench", "outliers", "--seeds", "1-x"], "'x' is not a whole number"),
        (["bench", "scale", "--workers", "abc"], "--workers"),
        (["bench", "scale", "--nodes", "abc"], "--nodes"),
        (["bench", "scale", "--nodes", "9,0"], "0 is not a count"),
        (["bench", "chunks", "--workers", "1,,x"], "--workers"),
        (["bench", "pnploc", "--tags", "2", "--workers", "1,x"], "--workers"),
        (["bench", "protocol", "--sizes", "5,a"], "--sizes"),
        (["bench", "virtual", "--seeds", ""], "--seeds"),
        (["simulate", "trackio", "--out", "o", "--duration", "inf"], "not a duration"),
        (["simulate", "trackio", "--out", "o", "--duration", "nan"], "not a duration"),
        (["simulate", "trackio", "--out", "o", "--duration", "-5"], "not a duration"),
        (["simulate", "trackio", "--out", "o", "--duration", "0"], "not a duration"),
        (["simulate", "trackio", "--out", "o", "--duration", "1e12"], "longer than a day"),
        (["simulate", "pnploc", "--out", "o", "--duration", "inf"], "not a duration"),
        (["simulate", "sweep", "--out", "o", "--duration", "nan"], "not a duration"),
        (["simulate", "camera", "--out", "o", "--duration", "inf"], "not a duration"),
        (["simulate", "pnploc", "--out", "o", "--clock-ppm", "nan"], "clock_ppm"),
        (["simulate", "trackio", "--out", "o", "--uav-speed", "inf"], "uav_speed_mps"),
        (["smooth", "log.jsonl", "--out", "o", "--chunk-s", "nan"], "batch.chunk_s"),
        (["bench", "live", "--protocols", "bogus"], "--protocols': 'bogus' is not"),
        (["bench", "trackio", "--radio", "clean,loud"], "--radio': unknown radio profile 'loud'"),
        (["bench", "pnploc", "--methods", "lm,xx"], "--methods': 'xx' is not"),
        (["bench", "locate3d", "--profiles", "loud"], "--profiles"),
        (["simulate", "trackio", "--out", "o", "--radio", "clean,harsh"], "--radio"),
        (["simulate", "pnploc", "--out", "o", "--space", "moon"], "--space"),
        (["smooth", "log.jsonl", "--out", "o", "--engine", "spark"], "--engine"),
        (["track", "log.jsonl", "--out", "o", "--protocol", "nope"], "--protocol"),
        (["bench", "scale", "--joint-max", "-1"], "--joint-max"),
        (["bench", "logs", "--seeds", "2-3"], "--seeds"),
        (["bench", "logs", "--count", "0"], "--seeds"),  # the old spelling, still taken
        (["simulate", "trackio", "--out", "o", "--hop1-static", "100000000"], "n_hop1_static"),
        (["simulate", "trackio", "--out", "o", "--nodes", "100000000"], "--nodes"),
        (["simulate", "camera", "--out", "o", "--people", "100000000"], "--people"),
        (["emulate", "trackio", "--pty", "--speed", "0"], "--speed"),
        (["emulate", "trackio", "--pty", "--speed", "nan"], "--speed"),
    ],
)
def test_a_bad_option_value_is_exit_2_and_one_line(
    argv: list[str],
    words: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    code, err = _run_main(argv, monkeypatch, capsys)
    line = _one_line(err)
    assert code == 2 and words in line and line.startswith("fgloc: error: ")
    assert not (tmp_path / "o").exists()  # refused before any work


def test_one_parser_for_seeds_and_counts() -> None:
    assert seeds_from("1-3") == [1, 2, 3] and seeds_from("4") == [4]
    assert seeds_from("1-3,7") == [1, 2, 3, 7]
    assert counts_from("1,2") == [1, 2] and counts_from("9, 50,") == [9, 50]
    for bad in ("abc", "5-1", "1-", "", "1-100000"):
        with pytest.raises(ValueError):
            seeds_from(bad)
    with pytest.raises(ConfigError, match="runs backwards"):
        seed_range("5-1")  # the library's own entry, for callers outside the CLI
    with pytest.raises(ValueError, match="seeds are 0 or more"):
        seeds_from("-3")  # it said "'' is not a whole number"


@pytest.mark.parametrize("duration", [math.inf, math.nan, -1.0, 0.0, 1e9])
def test_a_scenario_rejects_a_duration_that_never_ends(duration: float) -> None:
    with pytest.raises(ValidationError):
        TrackioScenario(duration_s=duration)


# --- progress ------------------------------------------------------------------------------


def test_progress_off_a_terminal_is_plain_lines() -> None:
    out = io.StringIO()
    with PlainProgress(270_000, "records", "smoothing", out) as bar:
        for _ in range(270):
            bar.update(1000)
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert [line.split(":")[1].split("%")[0].strip() for line in lines] == [
        str(p) for p in range(10, 101, 10)
    ]
    assert lines[-1].startswith("smoothing: 100 % (270,000 of 270,000 records, ")


def test_smooth_into_a_pipe_writes_no_carriage_returns(log: Path, tmp_path: Path) -> None:
    done = _child(["smooth", str(log), "--out", str(tmp_path / "o")])
    assert done.returncode == 0, done.stderr
    assert b"\r" not in done.stderr
    assert b"smoothing: 100 % (" in done.stderr
