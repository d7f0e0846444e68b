"""Real Ray head tests: many logs, and one long log's chunks, as Ray tasks on a real local Ray
head (127.0.0.1), against the local run. The tests without a head (a local Ray, unreachable
or wrong peers, runs.json) are `test_distributed`'s: apart, the two files run on two workers.

This process connects to the head once (`_init_ray`, as `fgloc smooth --engine ray` does) and
every test's run uses that connection (`_ray_session` takes an instance already connected): one
Ray job, so its worker processes, once started, take the next tests' tasks too.
"""

from __future__ import annotations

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
from fgloc.pipeline import distributed
from fgloc.pipeline.distributed import LogStatus, _init_ray, smooth_log, smooth_logs
from tests.helpers import estimate_lines

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real Ray head on 127.0.0.1, started as a user would (with a token: Ray's token
    authentication), and this process connected to it as fgloc connects (the probe, then
    `ray.init`); disconnected and stopped after the tests."""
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
            _init_ray(ray, f"127.0.0.1:{port}", 30.0)
            yield f"127.0.0.1:{port}"
        finally:
            ray.shutdown()
            subprocess.run([ray_bin, "stop", "--force"], env=env, capture_output=True, timeout=120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_ray_results_are_identical_to_the_local_run(
    smoothing_logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    logs = [smoothing_logs[0], smoothing_logs[2]]  # one simulated log and the corrupt one
    local = smooth_logs(logs, tmp_path / "local", load_config(), progress=False)
    on_ray = smooth_logs(
        logs,
        tmp_path / "ray",
        load_config(),
        engine="ray",
        address=ray_head,
        progress=False,
    )
    assert [s.state for s in on_ray] == [s.state for s in local]
    for a, b in zip(local[:1], on_ray[:1], strict=True):
        rows_a = [json.loads(line) for line in estimate_lines(a.out_dir)]
        rows_b = [json.loads(line) for line in estimate_lines(b.out_dir)]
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
    smoothing_logs: list[Path], tmp_path: Path, ray_head: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One retry (fgloc's are RETRIES) and one log that keeps dying: each death costs a new
    worker process, which imports GTSAM again (two such logs took 60 s of the tier)."""
    monkeypatch.setattr(distributed, "RETRIES", 1)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    retried = smooth_logs(
        smoothing_logs[:1],
        tmp_path / "a",
        load_config(),
        "ray",
        ray_head,
        progress=False,
        task=_dies_once,
    )
    assert retried[0].state == "finished"
    lost = smooth_logs(
        smoothing_logs[1:2],
        tmp_path / "b",
        load_config(),
        "ray",
        ray_head,
        progress=False,
        task=_always_dies,
    )
    assert len(lost) == 1 and lost[0].state.startswith("failed: ")


def test_smooth_many_logs_on_the_command_line_reports_each(
    smoothing_logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    args = ["smooth", *map(str, smoothing_logs), "--out", str(tmp_path), "--no-progress"]
    result = CliRunner().invoke(app, [*args, "--engine", "ray", "--address", ray_head])
    assert result.exit_code == 1, result.output  # one of the three failed
    assert "2 of 3 logs smoothed" in result.output
    assert "corrupt.jsonl: failed: NoAnchorsError" in result.output
    assert (tmp_path / "seed1" / "status.json").exists()
    assert (tmp_path / "seed2" / "estimates.jsonl").exists()


def test_one_long_log_s_chunks_as_ray_tasks_equal_the_local_chunks(
    smoothing_logs: list[Path], tmp_path: Path, ray_head: str
) -> None:
    from typer.testing import CliRunner

    from fgloc.cli.main import app

    base = ["smooth", str(smoothing_logs[0]), "--chunk-s", "4", "--no-progress", "--out"]
    local = CliRunner().invoke(app, [*base, str(tmp_path / "local")])
    on_ray = CliRunner().invoke(
        app, [*base, str(tmp_path / "ray"), "--engine", "ray", "--address", ray_head]
    )
    assert local.exit_code == 0 and on_ray.exit_code == 0, on_ray.output
    rows_a = [json.loads(x) for x in estimate_lines(str(tmp_path / "local"))]
    rows_b = [json.loads(x) for x in estimate_lines(str(tmp_path / "ray"))]
    assert rows_a and [(r["id"], r["t"]) for r in rows_a] == [(r["id"], r["t"]) for r in rows_b]
    xyz_a, xyz_b = [r["xyz"] for r in rows_a], [r["xyz"] for r in rows_b]
    np.testing.assert_allclose(xyz_a, xyz_b, rtol=0, atol=1e-9)
