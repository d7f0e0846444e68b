"""Many logs at once: locally and as Ray tasks on a real local Ray head (127.0.0.1)."""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fgloc.core.config import load_config
from fgloc.core.errors import ConfigError, WorkerError
from fgloc.io.logformat import write_log
from fgloc.pipeline.distributed import LogStatus, _probe, out_dirs, smooth_log, smooth_logs
from tests.helpers import simulated_testbed

ray = pytest.importorskip("ray")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("logs")
    paths = []
    for seed in (1, 2):
        path = root / f"seed{seed}.jsonl"
        write_log(path, simulated_testbed(seed=seed, duration_s=8.0).records)
        paths.append(path)
    corrupt = root / "corrupt.jsonl"
    corrupt.write_text('{"type": "range", "t": "soon"}\nnot json at all\n')
    paths.append(corrupt)
    return paths


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real Ray head on 127.0.0.1, started as a user would (with a token: Ray's token
    authentication), stopped after the tests."""
    port = _free_port()
    ray_bin = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    temp = tmp_path_factory.mktemp("ray")
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", **auth}
    start = [ray_bin, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}"]
    start += ["--num-cpus=2", "--include-dashboard=false", f"--temp-dir={temp}"]
    with pytest.MonkeyPatch.context() as mp:
        for key, value in auth.items():
            mp.setenv(key, value)  # this process connects as a client with the same token
        subprocess.run(start, check=True, env=env, capture_output=True, timeout=180)
        try:
            yield f"127.0.0.1:{port}"
        finally:
            subprocess.run([ray_bin, "stop", "--force"], env=env, capture_output=True, timeout=120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _estimates(out_dir: str) -> list[str]:
    return (Path(out_dir) / "estimates.jsonl").read_text().splitlines()


def test_every_log_gets_its_directory_and_a_corrupt_one_is_reported(
    logs: list[Path], tmp_path: Path
) -> None:
    statuses = smooth_logs(logs, tmp_path, load_config(), progress=False)
    assert [s.state for s in statuses[:2]] == ["finished", "finished"]
    assert statuses[2].state.startswith("failed: NoAnchorsError")
    assert statuses[2].bad_records == 2  # its two lines, counted
    runs = json.loads((tmp_path / "runs.json").read_text())
    assert [r["state"] for r in runs["logs"]] == [s.state for s in statuses]
    assert all(_estimates(s.out_dir) for s in statuses[:2])


_LISTENING = """
import json, signal, psutil
from fgloc.pipeline.distributed import _ray_session
def answer():
    return 42
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a handler of fgloc's own
with _ray_session(None) as ray:
    assert ray.get(ray.remote(answer).remote()) == 42
    listening = []
    for proc in psutil.Process().children(recursive=True):
        try:
            conns = proc.net_connections(kind="inet")
        except psutil.Error:
            continue
        listening += [c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN]
    kept = signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
print(json.dumps({"listening": listening, "handler_kept": kept}))
"""


def test_a_local_ray_that_fgloc_starts_listens_on_loopback_only() -> None:
    """Every listening socket of the Ray processes fgloc starts (GCS, raylet, workers,
    agents) is on 127.0.0.1, and fgloc's SIGTERM handler survives `ray.init`. In a child
    process: Ray keeps the first session's authentication for the rest of a process."""
    pytest.importorskip("psutil")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    done = subprocess.run(
        [sys.executable, "-c", _LISTENING],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found["handler_kept"]
    assert len(found["listening"]) >= 2, found  # the GCS and the raylet at least
    for ip in found["listening"]:
        assert ipaddress.ip_address(ip.removeprefix("::ffff:")).is_loopback, found


def test_an_unreachable_cluster_is_one_line_and_exit_code_6_within_the_timeout(
    logs: list[Path], tmp_path: Path
) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    args = ["smooth", str(logs[0]), "--out", str(tmp_path / "out"), "--engine", "ray"]
    args += ["--address", "127.0.0.1:1", "--connect-timeout", "3", "--no-progress"]
    done = subprocess.run(
        [sys.executable, "-m", "fgloc", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,  # Ray itself would retry for ever
        check=False,
    )
    assert done.returncode == 6, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in line


def test_a_port_that_does_not_speak_grpc_fails_within_the_timeout() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"127.0.0.1:{server.getsockname()[1]}"
        with pytest.raises(WorkerError, match="does not answer as a Ray cluster"):
            _probe(address, 0.5)  # it accepts (the backlog) and never says a word
    with pytest.raises(ConfigError):
        _probe("127.0.0.1:port", 0.5)


def test_a_peer_that_speaks_http2_but_is_no_ray_head_ends_within_the_timeout(
    logs: list[Path], tmp_path: Path
) -> None:
    """An HTTP/2 speaker passes the probe, and Ray's client would then retry for ever, deaf
    to Ctrl-C: the watchdog ends the run with one line and exit code 6."""
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    peers: list[socket.socket] = []

    def answer() -> None:
        server.settimeout(0.2)
        while server.fileno() != -1:
            try:
                peer, _ = server.accept()
            except OSError:
                continue
            peer.sendall(b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")  # an empty SETTINGS
            peers.append(peer)

    threading.Thread(target=answer, daemon=True).start()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    address = f"127.0.0.1:{server.getsockname()[1]}"
    args = ["smooth", str(logs[0]), "--out", str(tmp_path / "out"), "--engine", "ray"]
    args += ["--address", address, "--connect-timeout", "2", "--no-progress"]
    try:
        done = subprocess.run(
            [sys.executable, "-m", "fgloc", *args],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        server.close()
        for peer in peers:
            peer.close()
    assert done.returncode == 6, done.stderr
    assert "no Ray head answered within 2 s" in done.stderr.strip().splitlines()[-1]
    assert "Traceback" not in done.stderr


def test_ray_results_are_identical_to_the_local_run(
    logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    local = smooth_logs(logs, tmp_path / "local", load_config(), progress=False)
    on_ray = smooth_logs(
        logs, tmp_path / "ray", load_config(), engine="ray", address=ray_head, progress=False
    )
    assert [s.state for s in on_ray] == [s.state for s in local]
    for a, b in zip(local[:2], on_ray[:2], strict=True):
        rows_a = [json.loads(line) for line in _estimates(a.out_dir)]
        rows_b = [json.loads(line) for line in _estimates(b.out_dir)]
        assert [(r["id"], r["t"]) for r in rows_a] == [(r["id"], r["t"]) for r in rows_b]
        # to the last bits: another process can take another vectorised path through Eigen
        # for another alignment of its heap (when written: positions equal, covariances 1e-16)
        xyz_a, xyz_b = [r["xyz"] for r in rows_a], [r["xyz"] for r in rows_b]
        np.testing.assert_allclose(xyz_a, xyz_b, rtol=0, atol=1e-9)
        cov_a = [r["cov"] for r in rows_a if "cov" in r]
        cov_b = [r["cov"] for r in rows_b if "cov" in r]
        np.testing.assert_allclose(cov_a, cov_b, rtol=1e-9, atol=1e-12)


def _dies_once(log: str, out_dir: str, config: dict[str, Any], strict: bool) -> LogStatus:
    """A task whose worker process is killed the first time it runs (a node lost)."""
    marker = Path(out_dir + ".attempted")
    if not marker.exists():
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text("1")
        os._exit(1)
    return smooth_log(log, out_dir, config, strict)


def _always_dies(log: str, out_dir: str, config: dict[str, Any], strict: bool) -> LogStatus:
    os._exit(1)


def test_a_killed_ray_worker_is_retried_and_one_that_keeps_dying_is_reported(
    logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    retried = smooth_logs(
        logs[:1], tmp_path / "a", load_config(), "ray", ray_head, progress=False, task=_dies_once
    )
    assert retried[0].state == "finished"
    lost = smooth_logs(
        logs[:2], tmp_path / "b", load_config(), "ray", ray_head, progress=False, task=_always_dies
    )
    assert all(s.state.startswith("failed: ") for s in lost)
    assert len(lost) == 2


def test_repeated_log_names_get_distinct_directories(tmp_path: Path) -> None:
    dirs = out_dirs([Path("a/log.jsonl"), Path("b/log.jsonl"), Path("c/log.jsonl.gz")], tmp_path)
    assert [d.name for d in dirs] == ["log", "b-log", "c-log"]


def test_smooth_many_logs_on_the_command_line_reports_each(
    logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    args = ["smooth", *map(str, logs), "--out", str(tmp_path), "--no-progress"]
    result = CliRunner().invoke(app, [*args, "--engine", "ray", "--address", ray_head])
    assert result.exit_code == 1, result.output  # one of the three failed
    assert "2 of 3 logs smoothed" in result.output
    assert "corrupt.jsonl: failed: NoAnchorsError" in result.output
    assert (tmp_path / "seed1" / "status.json").exists()
    assert (tmp_path / "seed2" / "estimates.jsonl").exists()


def test_one_long_log_s_chunks_as_ray_tasks_equal_the_local_chunks(
    logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    base = ["smooth", str(logs[0]), "--chunk-s", "4", "--no-progress", "--out"]
    local = CliRunner().invoke(app, [*base, str(tmp_path / "local")])
    on_ray = CliRunner().invoke(
        app, [*base, str(tmp_path / "ray"), "--engine", "ray", "--address", ray_head]
    )
    assert local.exit_code == 0 and on_ray.exit_code == 0, on_ray.output
    rows_a = [json.loads(x) for x in _estimates(str(tmp_path / "local"))]
    rows_b = [json.loads(x) for x in _estimates(str(tmp_path / "ray"))]
    assert rows_a and [(r["id"], r["t"]) for r in rows_a] == [(r["id"], r["t"]) for r in rows_b]
    xyz_a, xyz_b = [r["xyz"] for r in rows_a], [r["xyz"] for r in rows_b]
    np.testing.assert_allclose(xyz_a, xyz_b, rtol=0, atol=1e-9)


def test_runs_json_says_how_far_a_stopped_log_got(logs: list[Path], tmp_path: Path) -> None:
    """A stop during the second log: runs.json says it was interrupted with the estimates its
    folder holds (it said "not run", 0 estimates), and the log after it was not run."""
    from fgloc.core.errors import Interrupted

    def stopped_in_the_second(log: str, out_dir: str, config: dict[str, Any], s: bool) -> Any:
        if len(list(Path(out_dir).parent.glob("*/status.json"))) == 0:
            return smooth_log(log, out_dir, config, s)
        run = {"state": "interrupted", "rounds": 3, "estimates": 17, "wall_s": 0.5}
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "status.json").write_text(json.dumps({"run": run}))
        raise Interrupted("interrupted (Ctrl-C)")

    out = tmp_path / "out"
    with pytest.raises(Interrupted):
        smooth_logs(
            [logs[0], logs[1], logs[0]],
            out,
            load_config(),
            progress=False,
            task=stopped_in_the_second,
        )
    runs = json.loads((out / "runs.json").read_text())["logs"]
    assert [r["state"] for r in runs] == ["finished", "interrupted", "not run"]
    assert runs[1]["estimates"] == 17
