"""The test tiers: every test is `unit`, `integration` or `accuracy` (`pytest -m unit`).

- unit: in this process, fast, every commit: Jacobians against numerical derivatives, formats
  round-tripping, bad input raising its typed error, solutions against truth within a
  tolerance. A unit test starts no process: `subprocess.Popen` and a multiprocessing
  worker's `start` raise inside one.
- integration: other processes, pseudo-terminals, a Ray head, the headless viewer.
- accuracy: benchmark gates against stored baselines (`tests/baselines/`).

A file's tier is set here (or by `pytestmark` in the file); a test may carry its own mark.
"""

from __future__ import annotations

import multiprocessing.process
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

TIERS = ("unit", "integration", "accuracy")

# files whose tests start processes, ptys, Ray or the viewer
INTEGRATION = {
    "test_bounded_cost.py",
    "test_cli.py",
    "test_determinism_cli.py",
    "test_distributed.py",
    "test_distributed_ray.py",
    "test_extreme_values.py",
    "test_live_devices.py",
    "test_live_e2e.py",
    "test_locate3d.py",
    "test_messages.py",
    "test_output_safety.py",
    "test_output_writers.py",
    "test_pnploc_tag.py",
    "test_reliability.py",
    "test_render.py",
    "test_render_live.py",
    "test_rerun_network.py",
    "test_rerun_view.py",
    "test_signals.py",
    "test_survey_cli.py",
    "test_geo_cli.py",
}
ACCURACY = {"test_accuracy_gates.py", "test_plaza.py"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(item.get_closest_marker(t) for t in TIERS):
            continue
        name = item.path.name
        tier = "integration" if name in INTEGRATION else "accuracy" if name in ACCURACY else "unit"
        item.add_marker(getattr(pytest.mark, tier))


class _NoProcess(subprocess.Popen):  # type: ignore[type-arg]
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError(
            "a unit test started a process: mark it (or its file) integration in tests/conftest.py"
        )


def _no_worker(self: object) -> None:
    raise AssertionError(
        "a unit test started a worker process: mark it (or its file) integration in "
        "tests/conftest.py"
    )


@pytest.fixture(autouse=True)
def _unit_tests_start_no_process(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    if request.node.get_closest_marker("unit") is not None:
        monkeypatch.setattr(subprocess, "Popen", _NoProcess)
        monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", _no_worker)
    yield


@pytest.fixture(scope="module")
def smoothing_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three logs to smooth as one run (`fgloc smooth A B C`): two short simulated ones
    (seeds 1 and 2, 8 s) and a corrupt one (two bad lines, no anchor)."""
    from fgloc.io.logformat import write_log
    from tests.helpers import simulated_testbed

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
