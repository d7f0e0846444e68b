"""Synthetic data for the tests, and the ways they run fgloc's command line, in one place."""

from __future__ import annotations

import sys
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fgloc.core.records import Anchor, Range, Record
from fgloc.sim.trackio import SimOutput, TrackioScenario, simulate_trackio

# the device mapping of the live decoders' tests: a UAV's tag, an anchor and a node
LIVE_MAPPING: dict[str, Any] = {
    "devices": {
        "C0A1": {"node": "uav"},
        "1000": {"node": "beacon1", "anchor": True},
        "1005": {"node": "s1", "sigma": 0.2},
    },
    "sources": {"/dev/ttyACM0": "c0a1"},
    "fix_sigma_m": 2.5,
}


def run_main(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    """`fgloc ARGV` through the real entry point, in this process: its exit code."""
    from fgloc.cli.main import main

    monkeypatch.setattr(sys, "argv", ["fgloc", *argv])
    with pytest.raises(SystemExit) as done:
        main()
        raise SystemExit(0)
    return int(done.value.code or 0)


def one_line_error(capsys: pytest.CaptureFixture[str], *words: str) -> str:
    """The run's stderr is one line, no traceback, holding every one of `words`."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err
    return err


@lru_cache(maxsize=8)
def simulated_testbed(seed: int = 3, duration_s: float = 40.0, **options: object) -> SimOutput:
    """The simulated TrackIO testbed. Its rounds are the fixed 6 Hz ones unless asked
    (`ranging="protocol"`, the simulator's default): the estimator tests' bounds were
    measured on them, and the protocol's rounds have tests of their own."""
    options = {"ranging": "fixed"} | options
    return simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, **options))


def anchors_square(size_m: float = 20.0, z_m: float = 0.0) -> list[Anchor]:
    corners = [(0, 0), (size_m, 0), (size_m, size_m), (0, size_m)]
    return [
        Anchor(f"a{i}", (float(x), float(y), z_m + i * 0.7)) for i, (x, y) in enumerate(corners)
    ]


def static_ranges(
    node: str,
    world_p: tuple[float, float, float],
    anchors: list[Anchor],
    times: np.ndarray,
    sigma_m: float = 0.05,
    seed: int = 0,
) -> list[Record]:
    """Ranges from a static node to every anchor at each time, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    out: list[Record] = []
    for t in times:
        for a in anchors:
            d = float(np.linalg.norm(np.subtract(world_p, a.xyz)))
            out.append(Range(float(t), node, a.id, d + rng.normal(0.0, sigma_m), sigma_m))
    return out


@lru_cache(maxsize=8)
def simulated_sweep(seed: int = 1, radio: str = "clean", **options: object):  # type: ignore[no-untyped-def]
    """The simulated multi-floor sweep (`fgloc.sim.sweep`), cached across tests; the log
    ends this long after the sweep: `track_s` (default 0)."""
    from fgloc.sim.sweep import SweepScenario, simulate_sweep

    track_s = float(options.pop("track_s", 0.0))  # type: ignore[arg-type]
    sc = SweepScenario.model_validate(dict(seed=seed, radio=radio, duration_s=1.0, **options))
    return simulate_sweep(sc.model_copy(update={"duration_s": sc.sweep_end_s() + 0.5 + track_s}))


def hover_sweep_ranges(
    rho_m: float,
    z_m: float,
    walk_mps: float = 0.0,
    sigma_m: float = 0.1,
    seed: int = 0,
    z_span_m: tuple[float, float] = (5.0, 17.0),
):  # type: ignore[no-untyped-def]
    """Ranges from a UAV hovering at the origin's xy and climbing through `z_span_m` and
    back at 1 m/s (bobbing 2 m every 4 s), 6 Hz, to a node `rho_m` away at height `z_m`,
    walking straight across at `walk_mps`; a `SweepRanges`."""
    from fgloc.systems.trackio.sweepfit import SweepRanges

    rng = np.random.default_rng(seed)
    lo, hi = z_span_m
    t = np.arange(0.0, 2.0 * (hi - lo), 1.0 / 6.0)
    uav_z = hi - np.abs(t - (hi - lo)) + 2.0 * np.sin(2 * np.pi * t / 4.0)
    world_c = np.column_stack([np.zeros_like(t), np.zeros_like(t), uav_z])
    node_xy = np.column_stack([walk_mps * (t - t.mean()), np.full_like(t, rho_m)])
    d = np.sqrt(np.sum(node_xy**2, axis=1) + (uav_z - z_m) ** 2)
    r = d + rng.normal(0.0, sigma_m, len(t))
    return SweepRanges(t, world_c, r, np.full(len(t), sigma_m))


def gauss_markov_fixes(
    rng: np.random.Generator, n: int, dt_s: float, sigma_m: float, tau_s: float, white_m: float
) -> np.ndarray:
    """Innovations (n x 3) of `n` fixes `dt_s` apart from a receiver whose bias is
    Gauss-Markov (sigma `sigma_m` per axis, time constant `tau_s`), with `white_m` of white
    noise."""
    phi = np.exp(-dt_s / tau_s)
    bias = np.zeros((n, 3))
    bias[0] = rng.normal(0.0, sigma_m, 3)
    for k in range(1, n):
        bias[k] = phi * bias[k - 1] + rng.normal(0.0, sigma_m * np.sqrt(1 - phi**2), 3)
    return bias + rng.normal(0.0, white_m, (n, 3))


def estimate_lines(out_dir: str | Path) -> list[str]:
    """The lines of a run's `estimates.jsonl` in `out_dir`."""
    return (Path(out_dir) / "estimates.jsonl").read_text().splitlines()
