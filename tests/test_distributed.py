"""Many logs at once, locally; a local Ray that fgloc starts; clusters that cannot be reached
or are no Ray head. The runs on a real Ray head are `test_distributed_ray`'s."""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from fgloc.core.config import load_config
from fgloc.core.errors import ConfigError, WorkerError
from fgloc.pipeline.distributed import _probe, out_dirs, smooth_log, smooth_logs
from tests.helpers import estimate_lines

ray = pytest.importorskip("ray")
ROOT = Path(__file__).resolve().parents[1]


def test_every_log_gets_its_directory_and_a_corrupt_one_is_reported(
    smoothing_logs: list[Path], tmp_path: Path
) -> None:
    statuses = smooth_logs(smoothing_logs, tmp_path, load_config(), progress=False)
    assert [s.state for s in statuses[:2]] == ["finished", "finished"]
    assert statuses[2].state.startswith("failed: NoAnchorsError")
    assert statuses[2].bad_records == 2  # its two lines, counted
    runs = json.loads((tmp_path / "runs.json").read_text())
    assert [r["state"] for r in runs["logs"]] == [s.state for s in statuses]
    assert all(estimate_lines(s.out_dir) for s in statuses[:2])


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
    smoothing_logs: list[Path], tmp_path: Path
) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    args = ["smooth", str(smoothing_logs[0]), "--out", str(tmp_path / "out"), "--engine", "ray"]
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
    smoothing_logs: list[Path], tmp_path: Path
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
    args = ["smooth", str(smoothing_logs[0]), "--out", str(tmp_path / "out"), "--engine", "ray"]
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


def test_repeated_log_names_get_distinct_directories(tmp_path: Path) -> None:
    dirs = out_dirs([Path("a/log.jsonl"), Path("b/log.jsonl"), Path("c/log.jsonl.gz")], tmp_path)
    assert [d.name for d in dirs] == ["log", "b-log", "c-log"]


def test_runs_json_says_how_far_a_stopped_log_got(
    smoothing_logs: list[Path], tmp_path: Path
) -> None:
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
            [smoothing_logs[0], smoothing_logs[1], smoothing_logs[0]],
            out,
            load_config(),
            progress=False,
            task=stopped_in_the_second,
        )
    runs = json.loads((out / "runs.json").read_text())["logs"]
    assert [r["state"] for r in runs] == ["finished", "interrupted", "not run"]
    assert runs[1]["estimates"] == 17
