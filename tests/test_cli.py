"""The command line end to end on a small simulated log, and its exit codes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.io.writers import read_tum_trajectory_file
from tests.helpers import one_line_error
from tests.helpers import run_main as _run_main

runner = CliRunner()


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    result = runner.invoke(
        app, ["simulate", "trackio", "--out", str(out), "--duration", "25", "--seed", "2"]
    )
    assert result.exit_code == 0, result.output
    return out


def test_simulate_writes_log_truth_and_scenario(sim_dir: Path) -> None:
    assert (sim_dir / "log.jsonl").stat().st_size > 0
    assert (sim_dir / "truth.jsonl").stat().st_size > 0
    scenario = json.loads((sim_dir / "scenario.json").read_text())
    assert scenario["duration_s"] == 25 and "round_hz" not in scenario  # 6 Hz, ran at 4.4
    assert scenario["round_hz_nominal"] == 6.0 and 4.0 < scenario["round_hz_achieved"] < 5.0


def test_track_writes_estimates_tum_files_status_and_a_recording(
    sim_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "track"
    result = runner.invoke(
        app,
        [
            "track",
            str(sim_dir / "log.jsonl"),
            "--out",
            str(out),
            "--rerun",
            "save",
            "--truth",
            str(sim_dir / "truth.jsonl"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "update p50" in result.output
    lines = (out / "estimates.jsonl").read_text().splitlines()
    assert lines and json.loads(lines[0])["type"] == "estimate"
    rows = read_tum_trajectory_file(out / "tum" / "uav.tum")
    assert len(rows) > 50
    status = json.loads((out / "status.json").read_text())
    assert {n["id"] for n in status["nodes"]} >= {"uav", "s1", "w1"}
    assert (out / "config.yaml").exists()
    assert (out / "recording.rrd").stat().st_size > 0
    evaluated = runner.invoke(
        app, ["eval", str(out / "estimates.jsonl"), str(sim_dir / "truth.jsonl")]
    )
    assert evaluated.exit_code == 0 and "hop1-static" in evaluated.output


def test_smooth_writes_estimates(sim_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "smooth"
    result = runner.invoke(
        app, ["smooth", str(sim_dir / "log.jsonl"), "--out", str(out), "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    assert (out / "estimates.jsonl").stat().st_size > 0


def test_bad_lines_are_reported_and_strict_mode_exits_with_code_2(
    sim_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "bad.jsonl"
    lines = (sim_dir / "log.jsonl").read_text().splitlines()[:400]
    lines.insert(50, '{"type": "range", "t": 1.0, "a": "uav", "b": "s1", "range": -3}')
    lines.insert(80, "garbage")
    log.write_text("\n".join(lines) + "\n")
    lenient = runner.invoke(app, ["track", str(log), "--out", str(tmp_path / "lenient")])
    assert lenient.exit_code == 0
    assert "2 bad lines skipped" in lenient.output and "line 51" in lenient.output
    code = _run_main(
        ["track", str(log), "--out", str(tmp_path / "strict"), "--strict"], monkeypatch
    )
    assert code == 2


def test_a_log_without_anchors_exits_with_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "no_anchor.jsonl"
    log.write_text(
        "\n".join(
            json.dumps({"type": "range", "t": 0.1 * i, "a": "x", "b": "y", "range": 3.0})
            for i in range(100)
        )
        + "\n"
    )
    assert _run_main(["track", str(log), "--out", str(tmp_path / "o")], monkeypatch) == 3
    assert "no anchor" in capsys.readouterr().err


def test_a_missing_file_is_one_line_not_a_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _run_main(["track", str(tmp_path / "nope.jsonl"), "--out", str(tmp_path)], monkeypatch)
    assert code == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "Traceback" not in err


def test_bench_fuzz_prints_no_untyped_exception() -> None:
    result = runner.invoke(app, ["bench", "fuzz", "--inputs", "300", "--seed", "5"])
    assert result.exit_code == 0, result.output
    assert "untyped exceptions: 0, broken invariants: 0" in result.output


def test_import_plaza_writes_a_log_the_reader_takes_strictly(tmp_path: Path) -> None:
    from fgloc.io.logformat import read_log

    result = runner.invoke(app, ["import", "plaza", "plaza2", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    records, report = read_log(tmp_path / "log.jsonl.gz", strict=True)
    kinds = {type(r).__name__ for r in records}
    assert {"Anchor", "Range", "Odometry"} <= kinds and report.bad == 0


def test_smooth_in_chunks_writes_every_node(sim_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "chunked"
    log = str(sim_dir / "log.jsonl")
    cfg = tmp_path / "overlap.yaml"  # 5 s beyond each chunk (the 20 s default: the whole log)
    cfg.write_text("batch:\n  overlap_s: 5\n")
    args = ["smooth", log, "--out", str(out), "--chunk-s", "10", "--no-progress"]
    args += ["--config", str(cfg)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    ids = {json.loads(line)["id"] for line in (out / "estimates.jsonl").read_text().splitlines()}
    truth = (sim_dir / "truth.jsonl").read_text().splitlines()
    assert ids == {json.loads(line)["id"] for line in truth}
    assert json.loads((out / "config.yaml").read_text().split("chunk_s:")[1].split()[0]) == 10.0


def test_bench_chunks_prints_whole_and_chunked_rows() -> None:
    args = ["bench", "chunks", "--duration", "12", "--chunk-s", "6", "--overlap-s", "3"]
    result = runner.invoke(app, [*args, "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "whole log" in result.output and "chunks, 1 worker" in result.output


def test_bench_uav_prints_both_gps_error_models() -> None:
    args = ["bench", "uav", "--seeds", "2-2", "--duration", "15", "--radio", "typical"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "random walk" in result.output and "Gauss-Markov 30 s" in result.output


def test_a_negative_chunk_length_is_a_configuration_error(
    sim_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = str(sim_dir / "log.jsonl")
    argv = ["smooth", log, "--out", str(tmp_path / "bad"), "--chunk-s", "-1", "--no-progress"]
    assert _run_main(argv, monkeypatch) == 2


def test_simulate_nodes_spreads_them_over_floors_with_a_uav_each(tmp_path: Path) -> None:
    args = ["simulate", "trackio", "--out", str(tmp_path), "--duration", "3", "--nodes", "20"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    truth = [json.loads(line) for line in (tmp_path / "truth.jsonl").read_text().splitlines()]
    ids = {row["id"] for row in truth}
    assert {"uav", "uav2"} <= ids
    assert len(ids - {"uav", "uav2"}) == 20
    assert len({row["xyz"][2] for row in truth if row["id"] in ("s1", "f2-s1")}) == 2


def test_track_with_the_decoupled_engine_in_two_workers(sim_dir: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "decoupled.yaml"
    cfg.write_text("online:\n  engine: decoupled\n  workers: 2\n  shard_nodes: 4\n")
    out = tmp_path / "track"
    args = ["track", str(sim_dir / "log.jsonl"), "--out", str(out), "--config", str(cfg)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    status = json.loads((out / "status.json").read_text())
    tracking = {n["id"] for n in status["nodes"] if n["state"] == "tracking"}
    assert {"uav", "s1", "w1", "d1"} <= tracking
    assert status["counts"]["graphs: node shards"] == 3


def test_bench_scale_prints_joint_and_decoupled_rows() -> None:
    args = ["bench", "scale", "--nodes", "9", "--duration", "8", "--workers", "1"]
    result = runner.invoke(app, [*args, "--joint-max", "9", "--batch-duration", "0"])
    assert result.exit_code == 0, result.output
    assert "joint" in result.output and "decoupled" in result.output


def test_help_lists_the_commands_by_what_users_do() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0, result.output
    out = result.output
    order = ["track", "smooth", "eval", "simulate", "plan", "network", "bench", "replay"]
    rows = [line.strip("│ ").split(" ")[0] for line in out.splitlines()]
    places = [rows.index(name) for name in order]
    assert places == sorted(places), out
    headings = ["Track, smooth and score", "Simulate, plan", "Benchmarks", "Live devices"]
    assert all(h in out for h in headings), out


@pytest.mark.parametrize("argv", [["track", "--help"], ["plan", "edges", "--help"]])
def test_usage_lines_read_fgloc_however_the_app_is_started(argv: list[str]) -> None:
    result = runner.invoke(app, argv)
    assert result.exit_code == 0, result.output
    assert f"Usage: fgloc {' '.join(argv[:-1])} [OPTIONS]" in result.output


@pytest.mark.parametrize("command", ["track", "smooth"])
def test_a_peer_network_log_names_the_command_that_can_use_it(
    command: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from fgloc.io.logformat import write_log
    from fgloc.sim.locate3d import small_scenario

    log = tmp_path / "peers.jsonl"
    write_log(log, small_scenario(1).records)
    out = tmp_path / "out"
    assert _run_main([command, str(log), "--out", str(out)], monkeypatch) == 2
    err = one_line_error(capsys, "peer network", f"fgloc network {log}")
    assert f"`fgloc {command}` cannot use" in err
    assert not out.exists()  # refused before any output


def test_several_logs_one_breaking_the_format_under_strict_exit_with_its_code(
    sim_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    lines = (sim_dir / "log.jsonl").read_text().splitlines()[:400]
    good, bad = tmp_path / "good.jsonl", tmp_path / "bad.jsonl"
    good.write_text("\n".join(lines) + "\n")
    bad.write_text("\n".join([*lines[:100], "garbage", *lines[100:]]) + "\n")
    argv = ["smooth", str(good), str(bad), "--out", str(tmp_path / "o"), "--no-progress"]
    assert _run_main([*argv, "--strict"], monkeypatch) == 2  # the LogFormatError's code
    runs = json.loads((tmp_path / "o" / "runs.json").read_text())["logs"]
    assert [run["exit_code"] for run in runs] == [0, 2]
    assert _run_main(argv, monkeypatch) == 0  # lenient: the bad line is skipped


def _leaf_commands() -> list[tuple[str, Any]]:
    import typer.main

    def walk(group: Any, path: str) -> list[tuple[str, Any]]:
        found = []
        for name, command in group.commands.items():
            if hasattr(command, "commands"):
                found += walk(command, f"{path}{name} ")
            else:
                found.append((f"{path}{name}", command))
        return found

    return walk(typer.main.get_command(app), "")


def test_every_command_takes_config_and_one_spelling_per_concept() -> None:
    leaves = _leaf_commands()
    assert (
        len(leaves) == 47
    )  # with bench badinput and kept (issue 24), speed (25), survey, import rosbag and lias,
    # bench plaza and lias, simulate and bench drone (26)
    for name, command in leaves:
        opts = {o for p in command.params for o in getattr(p, "opts", [])}
        assert "--config" in opts, name
        if name.startswith("bench "):  # a benchmark takes --seeds LIST (not live, real data)
            real = name in ("bench live", "bench plaza", "bench lias")  # a device, recordings
            assert "--seed" not in opts and ("--seeds" in opts or real), name
        assert "--duration" not in opts and "--until-idle" not in opts, name


def test_a_shared_config_is_checked_by_a_command_with_nothing_to_configure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("online:\n  lag_sec: 5\n")
    argv = ["simulate", "locate3d", "--out", str(tmp_path / "o"), "--config", str(cfg)]
    assert _run_main(argv, monkeypatch) == 2
    one_line_error(capsys, "lag_sec")
    assert not (tmp_path / "o").exists()


def test_old_spellings_are_still_taken() -> None:
    from fgloc.cli.spellings import modern

    assert modern(["simulate", "trackio", "--duration", "30", "--seed", "1"]) == [
        *("simulate", "trackio", "--duration-s", "30", "--seed", "1")
    ]
    assert modern(["bench", "trackio", "--seed=4", "--batch-hours", "0.5"]) == [
        *("bench", "trackio", "--seeds", "4", "--batch-s", "1800.0")
    ]
    assert modern(["bench", "logs", "--count", "3"]) == ["bench", "logs", "--seeds", "1-3"]
    assert modern(["bench", "protocol", "--simulated", "0"]) == [
        "bench",
        "protocol",
        "--no-simulated",
    ]
    assert modern(["snapshot", "r.rrd", "--at", "60"]) == ["snapshot", "r.rrd", "--at-s", "60"]
    assert modern(["plan", "anchors", "--at", "1,2"]) == ["plan", "anchors", "--at", "1,2"]


def test_plan_edges_writes_into_the_out_folder(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    assert (
        runner.invoke(
            app, ["simulate", "locate3d", "--scenario", "medium", "--out", str(sim)]
        ).exit_code
        == 0
    )
    out = tmp_path / "plan"
    result = runner.invoke(app, ["plan", "edges", str(sim / "candidates.jsonl"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "plan.jsonl").read_bytes() == (sim / "plan.jsonl").read_bytes()
