"""PnPLoc's deployments (§IV-A) as a simulator: anchors run the pipelined TWR schedule of
`fgloc.systems.pnploc.schedule` and tags overhear it.

Every message is simulated as events on a global clock. A POLL from the initiator A at T0;
each responder B_i, in its TDMA slot after hearing the POLL, sends its RESPONSE; A sends one
FINAL. Each device measures its intervals on its own clock, which runs fast or slow by a
constant drift (±20 ppm, IEEE 802.15.4's bound), and stamps each arrival with noise. An
arrival's time of flight carries the profile's noise (σ at the distance over √2 per
arrival, so a two-way range has the profile's σ), the positive NLOS excess of the walls it
crosses (episodes per link and wall, as in `fgloc.world.radio`), a share of people in the way
(a body-loss pseudo-wall on every link) and, rarely, a misdetected first path. A message is
lost with the link budget's odds (distance and wall loss); the tag logs one exchange when it
heard POLL, RESPONSE and FINAL.

It writes the same run twice: `log.jsonl` with the raw `twr_overheard` intervals, and
`tdoa.jsonl` with the TDoA the tag computes from them (eq. 3, the log format's `tdoa`
record), both with anchors, the tag's known holding height as `altitude` records, and one
truth file.

With `noise` (a family of `fgloc.sim.pnploc_noise`), each arrival's error is the family's
instead of the profile's; everything else about the run (which messages are heard, clocks,
power) is the same seed's.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from fgloc.core.records import Altitude, Anchor, Record, Tdoa, Truth, TwrOverheard
from fgloc.io.logformat import write_log
from fgloc.sim import MAX_DURATION_S, MAX_RATE_HZ
from fgloc.sim.pnploc_noise import ArrivalNoise, parse_noise
from fgloc.sim.trajectories import Polyline, Static, Trajectory
from fgloc.systems.pnploc.overheard import C_MPS, tdoa_from_overheard
from fgloc.systems.pnploc.schedule import Cycle, Schedule, ranging_schedule
from fgloc.world.radio import RadioModel, RadioName, RadioProfile, RangeChannel, Wall, radio_profile
from fgloc.world.spaces import SPACES, TAG_Z_M, Space

SpaceName = Literal["atrium", "building-l", "building-k", "office"]
BODY = Wall(0.0, 0.0, 0.0, 0.0, 0.08, 3.0)  # people in the way: on every link, in episodes
ANCHOR_LINK = RadioModel(loss50_m=45.0, max_range_m=50.0)  # anchors on tripods, clear of crowds
TAG_LINK = RadioModel(loss50_m=38.0, max_range_m=42.0)  # a handheld tag
TIMESTAMP_NOISE_S = 0.1e-9  # a DW1000's receive timestamp, beside the channel's noise
# a space's own schedule where it has one (slot_s, max_responders): the office's anchors
# initiate at 4 Hz with up to 5 responders, 10 cycles of 8 slots in 0.25 s
SPACE_SCHEDULES: dict[str, tuple[float, int]] = {"office": (0.25 / 80, 5)}


class PnplocScenario(BaseModel):
    """Options of a simulated PnPLoc deployment (defaults: one walking and two static tags
    in Building K, 60 s, the `typical` profile)."""

    seed: int = 1
    space: SpaceName = "building-k"
    model_config = ConfigDict(allow_inf_nan=False)  # inf s or Hz would never end

    duration_s: float = Field(60.0, gt=0, le=MAX_DURATION_S)
    t0_s: float = 0.0
    radio: RadioName = "typical"
    n_walking: int = Field(1, ge=0)
    n_static: int = Field(2, ge=0)
    walk_speed_mps: float = Field(1.2, gt=0)
    clock_ppm: float = Field(20.0, ge=0, description="each device's drift is uniform within this")
    slot_s: float = Field(2e-3, gt=0)
    max_responders: int = Field(8, ge=1)
    altitude_hz: float = Field(1.0, gt=0, le=MAX_RATE_HZ)
    altitude_sigma_m: float = Field(0.2, gt=0)
    truth_hz: float = Field(10.0, gt=0, le=MAX_RATE_HZ)
    write_tdoa_sigma: bool = Field(True, description="tdoa.jsonl records carry their sigma")
    noise: str | None = Field(
        None, description="a TDoA noise family FAMILY[@STRENGTH] instead of the profile's"
    )
    survey_error: dict[str, tuple[float, float, float]] = Field(
        default_factory=dict,
        description="anchor -> how far (x, y, z m) its logged position is from its true one",
    )

    @field_validator("noise")
    @classmethod
    def _known_noise(cls, value: str | None) -> str | None:
        spec = parse_noise(value)  # a ConfigError for an unknown family
        return None if spec is None else str(spec)

    @model_validator(mode="after")
    def _space_schedule(self) -> PnplocScenario:
        """A space with a schedule of its own gets it unless one was given."""
        slot_s, responders = SPACE_SCHEDULES.get(self.space, (self.slot_s, self.max_responders))
        if "slot_s" not in self.model_fields_set:
            self.slot_s = slot_s
        if "max_responders" not in self.model_fields_set:
            self.max_responders = responders
        return self

    def radio_profile(self) -> RadioProfile:
        return radio_profile(self.radio)

    def floor(self) -> Space:
        return SPACES[self.space]()


@dataclass
class SimTag:
    id: str
    group: str  # walking or static
    trajectory: Trajectory


@dataclass
class PnplocOutput:
    """The run: both logs (anchors first, then time order), the truth and the schedule."""

    overheard: list[Record]
    tdoa: list[Record]
    truth: list[Truth]
    tags: list[SimTag]
    space: Space
    schedule: Schedule
    scenario: PnplocScenario
    stats: dict[str, int] = field(default_factory=dict)


def anchor_reach(space: Space) -> dict[str, set[str]]:
    """Which anchors each anchor puts in its POLL: those its link reaches at even odds."""
    pos = {a: np.asarray(p) for a, p in space.anchors.items()}
    reach: dict[str, set[str]] = {a: set() for a in pos}
    for a in pos:
        for b in pos:
            if a != b:
                walls = ANCHOR_LINK.crossings(pos[a], pos[b], space.walls)
                if ANCHOR_LINK.success_prob(float(np.linalg.norm(pos[a] - pos[b])), walls) > 0.5:
                    reach[a].add(b)
    return reach


def tag_trajectories(sc: PnplocScenario, space: Space, rng: np.random.Generator) -> list[SimTag]:
    """Walkers on the space's route, spread along it; static tags on its spots (then at
    random points of the floor)."""
    tags = []
    loop = Polyline(space.route, TAG_Z_M, sc.walk_speed_mps, closed=True)
    length = float(
        np.linalg.norm(np.diff(np.array(space.route + space.route[:1]), axis=0), axis=1).sum()
    )
    for k in range(sc.n_walking):
        phase = k * length / max(sc.n_walking, 1) / sc.walk_speed_mps
        tags.append(SimTag(f"tag{k + 1}", "walking", dataclasses.replace(loop, phase_s=phase)))
    for k in range(sc.n_static):
        xy = space.spots[k] if k < len(space.spots) else _random_spot(space, rng)
        tags.append(SimTag(f"static{k + 1}", "static", Static((*xy, TAG_Z_M))))
    return tags


def _random_spot(space: Space, rng: np.random.Generator) -> tuple[float, float]:
    x0, y0, x1, y1 = space.outline[int(rng.integers(len(space.outline)))]
    return float(rng.uniform(x0 + 0.5, x1 - 0.5)), float(rng.uniform(y0 + 0.5, y1 - 0.5))


@dataclass
class _Link:
    """One message's path: the walls it crosses (with people in the way) and its length."""

    walls: list[Wall]
    dist_m: float


@dataclass
class _Air:
    """Message arrivals of one run: which are heard, when, and how strongly."""

    walls: tuple[Wall, ...]
    channel: RangeChannel
    rng: np.random.Generator
    noise: ArrivalNoise | None = None

    def link(self, p_tx: np.ndarray, p_rx: np.ndarray) -> _Link:
        crossed = TAG_LINK.crossings(p_tx, p_rx, self.walls)
        return _Link([*crossed, BODY], float(np.linalg.norm(p_tx - p_rx)))

    def heard(self, model: RadioModel, link: _Link) -> bool:
        return bool(self.rng.random() < model.success_prob(link.dist_m, link.walls))

    def flight_s(self, t_s: float, tx: str, rx: str, link: _Link) -> float:
        """The time of flight as the receiver stamps it (s): the white part of the profile's
        range noise over √2, the NLOS excess of the link's walls, a misdetected first path,
        and the receiver's timestamp noise."""
        _, label = self.channel.measure(t_s, tx, rx, link.dist_m, link.walls)
        if self.noise is None:
            excess = label.noise_m / np.sqrt(2.0) + label.nlos_m + label.outlier_m
        else:  # the family's error; the profile's was drawn all the same (the same losses)
            walls = [w for w in link.walls if w is not BODY]
            excess = self.noise.error_m(t_s, tx, rx, link.dist_m, walls)
        return (link.dist_m + excess) / C_MPS + float(self.rng.normal(0.0, TIMESTAMP_NOISE_S))

    def rx_dbm(self, link: _Link) -> float:
        return TAG_LINK.rx_dbm(link.dist_m, link.walls, self.rng)


def simulate_pnploc(sc: PnplocScenario) -> PnplocOutput:
    """Run the deployment: every round of the schedule, every cycle, every tag."""
    rng = np.random.default_rng(sc.seed)
    space = sc.floor()
    schedule = ranging_schedule(anchor_reach(space), space.anchors, sc.slot_s, sc.max_responders)
    tags = tag_trajectories(sc, space, rng)
    spec = parse_noise(sc.noise)
    noise = None
    if spec is not None:  # its own generator: the run's other draws stay the seed's
        noise = ArrivalNoise(spec, sc.radio_profile(), np.random.default_rng([sc.seed, 24]))
    air = _Air(space.walls, RangeChannel(sc.radio_profile(), rng), rng, noise)
    devices = [*sorted(space.anchors), *(t.id for t in tags)]
    drift = {d: float(rng.uniform(-1.0, 1.0)) * sc.clock_ppm * 1e-6 for d in devices}
    run = _Run(sc, space, air, drift)
    for r in range(int(sc.duration_s / schedule.round_s)):
        for cycle in schedule.cycles:
            t_poll = r * schedule.round_s + cycle.poll_s
            at = {t.id: t.trajectory.positions(np.array([t_poll]))[0] for t in tags}
            run.cycle(cycle, t_poll, at)
    overheard = sorted(run.exchanges, key=lambda rec: rec.t)
    profile = sc.radio_profile()
    surveyed = {
        a: tuple(float(v) for v in np.add(p, sc.survey_error.get(a, (0.0, 0.0, 0.0))))
        for a, p in space.anchors.items()
    }
    at = {a: np.asarray(p) for a, p in surveyed.items()}
    tdoa: list[Record] = []
    for rec in overheard:
        converted = tdoa_from_overheard(rec, at)
        if isinstance(converted, Tdoa):
            sigma = profile.sigma_m if sc.write_tdoa_sigma else None
            tdoa.append(dataclasses.replace(converted, tdoa=round(converted.tdoa, 4), sigma=sigma))
    head: list[Record] = [Anchor(a, p, None) for a, p in sorted(surveyed.items())]  # type: ignore[arg-type]
    heights = _altitudes(sc, tags)
    return PnplocOutput(
        head + _merged(overheard, heights),
        head + _merged(tdoa, heights),
        _truth(sc, tags),
        tags,
        space,
        schedule,
        sc,
        run.stats | {"rounds": int(sc.duration_s / schedule.round_s)},
    )


@dataclass
class _Run:
    sc: PnplocScenario
    space: Space
    air: _Air
    drift: dict[str, float]
    exchanges: list[TwrOverheard] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=lambda: {"exchanges": 0, "overheard": 0})
    _anchor_links: dict[tuple[str, str], _Link] = field(default_factory=dict)

    def cycle(self, cycle: Cycle, t_poll_s: float, tags_at: dict[str, np.ndarray]) -> None:
        """One initiator's POLL, its responders' RESPONSEs and its FINAL. Event times are
        from the POLL's departure; `t_poll_s` (run time) places NLOS episodes."""
        a, air, anchors = cycle.initiator, self.air, self.space.anchors
        final_s = cycle.final_s - cycle.poll_s
        tag_links = {tag: air.link(np.asarray(anchors[a]), p) for tag, p in tags_at.items()}
        heard_a = {  # the tag heard both the POLL and the FINAL: when (from the POLL)
            tag: (
                air.flight_s(t_poll_s, a, tag, link),
                final_s + air.flight_s(t_poll_s, a, tag, link),
            )
            for tag, link in tag_links.items()
            if air.heard(TAG_LINK, link) and air.heard(TAG_LINK, link)
        }
        for slot, b in enumerate(cycle.responders, start=1):
            self._exchange(a, b, slot, final_s, t_poll_s, tags_at, heard_a, tag_links)

    def _exchange(
        self,
        a: str,
        b: str,
        slot: int,
        final_s: float,
        t_poll_s: float,
        tags_at: dict[str, np.ndarray],
        heard_a: dict[str, tuple[float, float]],
        tag_links: dict[str, _Link],
    ) -> None:
        air, ab = self.air, self._anchor_link(a, b)
        if not all(air.heard(ANCHOR_LINK, ab) for _ in range(3)):
            return  # B missed the POLL or the FINAL, or A the RESPONSE: no exchange
        self.stats["exchanges"] += 1
        poll_rx_b = air.flight_s(t_poll_s, a, b, ab)
        resp_tx = poll_rx_b + slot * self.sc.slot_s
        resp_rx_a = resp_tx + air.flight_s(t_poll_s, b, a, ab)
        final_rx_b = final_s + air.flight_s(t_poll_s, a, b, ab)
        ea, eb = 1.0 + self.drift[a], 1.0 + self.drift[b]
        ra, da = resp_rx_a * ea, (final_s - resp_rx_a) * ea
        rb, db = (final_rx_b - resp_tx) * eb, (resp_tx - poll_rx_b) * eb
        p_b = np.asarray(self.space.anchors[b])
        for tag, (poll_rx_t, final_rx_t) in heard_a.items():
            link = air.link(p_b, tags_at[tag])
            if not air.heard(TAG_LINK, link):
                continue
            resp_rx_t = resp_tx + air.flight_s(t_poll_s, b, tag, link)
            et = 1.0 + self.drift[tag]
            rx = min(air.rx_dbm(tag_links[tag]), air.rx_dbm(link))
            t = self.sc.t0_s + t_poll_s + final_rx_t
            rt1, rt2 = (resp_rx_t - poll_rx_t) * et, (final_rx_t - resp_rx_t) * et
            self.exchanges.append(
                TwrOverheard(t, tag, a, b, ra, da, rb, db, rt1, rt2, round(rx, 1))
            )
            self.stats["overheard"] += 1

    def _anchor_link(self, a: str, b: str) -> _Link:
        key = (min(a, b), max(a, b))
        if key not in self._anchor_links:
            p, q = np.asarray(self.space.anchors[a]), np.asarray(self.space.anchors[b])
            self._anchor_links[key] = self.air.link(p, q)
        return self._anchor_links[key]


def _altitudes(sc: PnplocScenario, tags: list[SimTag]) -> list[Record]:
    """Each tag's known holding height (not its true one), at `altitude_hz`."""
    times = np.arange(0.0, sc.duration_s, 1.0 / sc.altitude_hz)
    return [
        Altitude(float(sc.t0_s + t), tag.id, TAG_Z_M, sc.altitude_sigma_m)
        for t in times
        for tag in tags
    ]


def _merged(records: Sequence[Record], heights: list[Record]) -> list[Record]:
    both = [*records, *heights]
    return sorted(both, key=lambda rec: float(getattr(rec, "t", 0.0)))


def _truth(sc: PnplocScenario, tags: list[SimTag]) -> list[Truth]:
    times = np.arange(0.0, sc.duration_s, 1.0 / sc.truth_hz)
    out = []
    for tag in tags:
        for t, p in zip(times, tag.trajectory.positions(times), strict=True):
            xyz = (round(float(p[0]), 4), round(float(p[1]), 4), round(float(p[2]), 4))
            out.append(Truth(float(sc.t0_s + t), tag.id, xyz))
    return sorted(out, key=lambda tr: tr.t)


def write_pnploc(out: PnplocOutput, out_dir: Path) -> tuple[Path, Path, Path]:
    """Write `log.jsonl` (overheard intervals), `tdoa.jsonl`, `truth.jsonl`, `scenario.json`
    and `schedule.json` (each anchor's slots, the round and the update rate) to `out_dir`."""
    from fgloc.io.names import PNPLOC_SIMULATION
    from fgloc.io.outputs import own_files

    paths = out_dir / "log.jsonl", out_dir / "tdoa.jsonl", out_dir / "truth.jsonl"
    with own_files(out_dir, PNPLOC_SIMULATION):  # fgloc's earlier ones replaced, no others
        write_log(paths[0], out.overheard)
        write_log(paths[1], out.tdoa)
        write_log(paths[2], out.truth)
        (out_dir / "scenario.json").write_text(out.scenario.model_dump_json(indent=2) + "\n")
        schedule = {
            "round_s": out.schedule.round_s,
            "update_hz": out.schedule.update_hz,
            "slot_s": out.schedule.slot_s,
            "slots": {a: out.schedule.slots_of(a) for a in sorted(out.space.anchors)},
        }
        (out_dir / "schedule.json").write_text(json.dumps(schedule, indent=1) + "\n")
    return paths
