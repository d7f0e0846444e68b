"""A drone indoors among a few fixed anchors, the case issue 26 met on real data: anchors at
about one height (or on one line), each range long by its anchor's antenna delay.

A room `room_m` square with four anchors: at its corners at `anchor_z_m` (`plane`, e.g.
0.2 m on the floor or 2.6 m under the ceiling), or along one wall (`line`), each height
jittered by `anchor_jitter_m`. Each anchor's ranges read long by a delay drawn uniformly in
`delay_m` (per anchor, constant: what the log does not say). The drone takes off from the
floor and flies a seeded Lissajous figure at heights `fly_z_m`, a partition in the room
putting some links behind it; its ranges go round the anchors at `rate_hz` each, through
`fgloc.world.radio`'s range channel under a radio profile or a noise family
(`typical+nlos-iid`: NLOS on the partition's crossings, multipath, outliers, a declared
sigma that is wrong). A `region` record (the room, `z_min` 0 and, with `ceiling`, `z_max`
the ceiling) says what a user knows. Deterministic for a seed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.core.records import Anchor, Range, Region, Truth, vec3
from fgloc.io.logformat import write_log
from fgloc.world.radio import RadioModel, RangeChannel, Wall, radio_profile

LAYOUTS = ("floor", "ceiling", "line")
TAKEOFF_S = 6.0


@dataclass(frozen=True)
class DroneScenario:
    seed: int = 1
    duration_s: float = 120.0
    layout: str = "floor"  # floor: anchors at 0.2 m; ceiling: at 2.6 m; line: along a wall
    radio: str = "typical"
    room_m: float = 8.0
    rate_hz: float = 6.0  # each anchor's
    delay_m: tuple[float, float] = (0.16, 0.35)
    anchor_jitter_m: float = 0.03
    fly_z_m: tuple[float, float] = (0.5, 1.8)
    ceiling_m: float = 3.0
    region: bool = True
    ceiling: bool = True  # the region's z_max

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"unknown layout {self.layout!r}: use {', '.join(LAYOUTS)}")
        if not self.duration_s > 0 or not self.rate_hz > 0:
            raise ConfigError("the duration and the rate must be positive")


@dataclass
class DroneRun:
    records: list[Anchor | Range | Region]
    truth: list[Truth]
    delays_m: dict[str, float]


def anchor_positions(s: DroneScenario, rng: np.random.Generator) -> np.ndarray:
    h = s.room_m / 2 - 0.5
    if s.layout == "line":
        xy = np.array([[-h, -h], [-h / 3, -h], [h / 3, -h], [h, -h]])
        z = np.full(4, 1.5)
    else:
        xy = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        z = np.full(4, 0.2 if s.layout == "floor" else 2.6)
    return np.column_stack([xy, z + rng.normal(0.0, s.anchor_jitter_m, 4)])


def drone_path(s: DroneScenario, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Positions (n x 3) at `t`: on the floor, up over TAKEOFF_S, then the figure."""
    fx, fy, fz = rng.uniform(0.018, 0.035), rng.uniform(0.035, 0.06), rng.uniform(0.03, 0.06)
    px, py, pz = rng.uniform(0, 2 * np.pi, 3)
    amp = s.room_m / 2 - 1.5
    x = amp * np.sin(2 * np.pi * fx * t + px)
    y = amp * 0.8 * np.sin(2 * np.pi * fy * t + py)
    lo, hi = s.fly_z_m
    z = lo + (hi - lo) * 0.5 * (1 + np.sin(2 * np.pi * fz * t + pz))
    up = np.clip(t / TAKEOFF_S, 0.0, 1.0)[:, None]
    start = np.array([x[0], y[0], 0.1])
    return start + up * (np.column_stack([x, y, z]) - start)


def simulate_drone(s: DroneScenario) -> DroneRun:
    rng = np.random.default_rng(s.seed)
    anchors = anchor_positions(s, rng)
    names = [f"A{i}" for i in range(len(anchors))]
    delays = rng.uniform(*s.delay_m, len(anchors))
    profile = radio_profile(s.radio)
    channel = RangeChannel(profile, np.random.default_rng([s.seed, 1]))
    partition = Wall(0.0, -s.room_m / 2, 0.0, 0.0, 0.3, 3.0)  # half a wall across the room
    records: list[Anchor | Range | Region] = [
        Anchor(id=n, xyz=vec3(p)) for n, p in zip(names, anchors, strict=True)
    ]
    if s.region:
        c = s.room_m / 2
        records.append(
            Region(
                polygon=((-c, -c), (c, -c), (c, c), (-c, c)),
                inside=True,
                id="room",
                z_min=0.0,
                z_max=s.ceiling_m if s.ceiling else None,
            )
        )
    step = 1.0 / (s.rate_hz * len(anchors))
    t = np.arange(0.0, s.duration_s, step)
    path = drone_path(s, t, np.random.default_rng([s.seed, 2]))
    model = RadioModel()
    for k, (tk, p) in enumerate(zip(t.tolist(), path, strict=True)):
        j = k % len(anchors)
        dist = float(np.linalg.norm(p - anchors[j]))
        walls = model.crossings(p, anchors[j], (partition,))
        measured, _ = channel.measure(tk, names[j], "drone", dist, walls)
        records.append(
            Range(
                t=round(tk, 6),
                a=names[j],
                b="drone",
                range=round(measured + float(delays[j]), 4),
                sigma=profile.declared_sigma_m,
            )
        )
    every = max(1, round(0.1 / step))
    truth = [
        Truth(t=round(float(tk), 6), id="drone", xyz=vec3(p), group="drone")
        for tk, p in zip(t[::every], path[::every], strict=True)
    ]
    return DroneRun(records, truth, dict(zip(names, delays.round(4).tolist(), strict=True)))


def write_drone(run: DroneRun, s: DroneScenario, out: Path) -> tuple[Path, Path]:
    """log.jsonl, truth.jsonl and scenario.json (with the delays the log does not carry),
    into a folder fgloc may write (`own_files`: its earlier ones replaced, no others)."""
    from fgloc.io.names import DRONE_SIMULATION
    from fgloc.io.outputs import own_files

    log_path, truth_path = out / "log.jsonl", out / "truth.jsonl"
    scenario = {
        "seed": s.seed,
        "duration_s": s.duration_s,
        "layout": s.layout,
        "radio": s.radio,
        "delays_m": run.delays_m,
    }
    with own_files(out, DRONE_SIMULATION):
        write_log(log_path, run.records)
        write_log(truth_path, run.truth)
        (out / "scenario.json").write_text(json.dumps(scenario, indent=1) + "\n")
    return log_path, truth_path
