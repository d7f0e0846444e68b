"""The same log shifted in time, and under another PYTHONHASHSEED, gives the same estimates:
`fgloc track` and `fgloc smooth`, each in its own process (the decoupled engine: the tool
below, and the in-process tests).

A shift is exact: the log is first rounded to the float grid of its shifted times (a log on
a Unix clock, moved back to zero, is exactly that), so the two logs hold the same time
differences bit for bit and any difference in the estimates is the estimator's.

Also a tool: `python tests/test_determinism_cli.py LOG [--smooth] [--decoupled]` prints, for
every shift and hash seed, the largest position difference against shift 0, seed 0.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

TOL_M = 1e-6
SHIFTS_S = (0.05, 1000.0, 1.7e9)
DECOUPLED_YAML = "online: {engine: decoupled}\n"


def shifted_lines(lines: list[str], shift_s: float, exact_for: float) -> list[str]:
    """The log's lines with every time moved by `shift_s`, each time first put on the float
    grid of `t + exact_for` (so that shifting by `exact_for` and back is exact)."""
    out = []
    for line in lines:
        doc = json.loads(line)
        for key in ("t", "t0"):
            if isinstance(doc.get(key), float | int):
                t = (doc[key] + exact_for) - exact_for
                doc[key] = t + shift_s
        out.append(json.dumps(doc))
    return out


@dataclass
class Run:
    ids: list[str]
    t: np.ndarray
    xyz: np.ndarray


TREE = Path(__file__).resolve().parents[1]
# the CLI's entry called as a library function: an older tree re-executed `python -m fgloc`
# to pin PYTHONHASHSEED, which would hide what the seed changes
ENTRY = "import sys; from fgloc.cli.main import main; sys.argv[0] = 'fgloc'; main()"


def run_fgloc(
    command: str, log: Path, out: Path, hash_seed: str, config: Path | None = None
) -> Run:
    """`fgloc COMMAND LOG --out OUT` in a fresh interpreter with the given PYTHONHASHSEED."""
    env = dict(os.environ, PYTHONHASHSEED=hash_seed, PYTHONPATH=str(TREE))
    argv = [sys.executable, "-c", ENTRY, command, str(log), "--out", str(out)]
    if config is not None:
        argv += ["--config", str(config)]
    subprocess.run(argv, env=env, cwd=out.parent, check=True, capture_output=True)
    docs = [json.loads(x) for x in (out / "estimates.jsonl").read_text().splitlines()]
    return Run(
        [d["id"] for d in docs],
        np.array([d["t"] for d in docs]),
        np.array([d["xyz"] for d in docs]),
    )


def difference_m(a: Run, b: Run, shift_s: float) -> float:
    """The largest position difference between two runs' estimates, matched in order; inf
    when they are not the same estimates (nodes, count, times)."""
    if a.ids != b.ids or len(a.t) != len(b.t):
        return float("inf")
    if len(a.t) and np.max(np.abs(b.t - shift_s - a.t)) > 1e-5 * max(1.0, abs(shift_s) * 1e-9):
        return float("inf")
    return float(np.max(np.linalg.norm(a.xyz - b.xyz, axis=1))) if len(a.t) else 0.0


def compare(
    log: Path,
    scratch: Path,
    command: str,
    cases: list[tuple[float, str]],
    config: Path | None = None,
) -> dict[tuple[float, str], float]:
    """Runs the log at shift 0 under seed 0 and at each (shift, seed) of `cases`; the
    largest position difference of each against the first."""
    lines = log.read_text().splitlines()
    grid = max((abs(shift) for shift, _ in cases), default=0.0)
    logs: dict[float, Path] = {}
    for shift in {0.0} | {shift for shift, _ in cases}:
        logs[shift] = scratch / f"shift-{shift!r}.jsonl"
        logs[shift].write_text("\n".join(shifted_lines(lines, shift, grid)) + "\n")
    base = run_fgloc(command, logs[0.0], scratch / "out-0-0", "0", config)
    return {
        (shift, seed): difference_m(
            base,
            run_fgloc(command, logs[shift], scratch / f"out-{shift!r}-{seed}", seed, config),
            shift,
        )
        for shift, seed in cases
    }


def _random_seed() -> str:
    return str(random.Random().randrange(2, 2**32 - 1))


def _random_shift() -> float:
    return random.Random().uniform(0.0, 2e9)


@pytest.fixture(scope="module")
def trackio_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from fgloc.io.logformat import write_records
    from tests.helpers import simulated_testbed

    path = tmp_path_factory.mktemp("det") / "log.jsonl"
    with path.open("w") as f:
        write_records(f, simulated_testbed(seed=3, duration_s=12.0).records)
    return path


@pytest.mark.parametrize(
    ("command", "engine", "cases"),
    [
        ("track", "joint", [(0.05, "1"), ("random", "random")]),
        ("smooth", "joint", [(1.7e9, "1")]),
    ],
)
def test_the_same_estimates_shifted_and_under_any_hash_seed(
    trackio_log: Path,
    tmp_path: Path,
    command: str,
    engine: str,
    cases: list[tuple[float | str, str]],
) -> None:
    """Each case against the log unshifted under PYTHONHASHSEED=0 (the in-process tests,
    `test_determinism.py`, take every shift on every engine). A `random` shift or seed is
    drawn here, not at collection: pytest-xdist's workers must collect the same names."""
    cases_run = [
        (
            _random_shift() if shift == "random" else float(shift),
            _random_seed() if seed == "random" else seed,
        )
        for shift, seed in cases
    ]
    config = None
    if engine == "decoupled":
        config = tmp_path / "decoupled.yaml"
        config.write_text(DECOUPLED_YAML)
    diffs = compare(trackio_log, tmp_path, command, cases_run, config)
    assert max(diffs.values()) < TOL_M, diffs


def main() -> None:
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path)
    parser.add_argument("--command", default="track", choices=["track", "smooth"])
    parser.add_argument("--decoupled", action="store_true")
    parser.add_argument("--seeds", default="0,1,12345")
    parser.add_argument("--tree", type=Path, default=TREE, help="the fgloc tree to run")
    args = parser.parse_args()
    globals()["TREE"] = args.tree.resolve()
    shifts = (0.0, *(s for s in SHIFTS_S if isinstance(s, float)), random.Random(7).uniform(0, 2e9))
    seeds = args.seeds.split(",")
    cases = [(shift, seed) for shift in shifts for seed in seeds if (shift, seed) != (0.0, "0")]
    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        config = None
        if args.decoupled:
            config = Path(tmp) / "decoupled.yaml"
            config.write_text(DECOUPLED_YAML)
        diffs = compare(args.log, Path(tmp), args.command, cases, config)
    for (shift, seed), d in diffs.items():
        print(f"shift {shift:>14.6f} s  PYTHONHASHSEED {seed:>6}: max |dxyz| {d:.3g} m")


if __name__ == "__main__":
    main()
