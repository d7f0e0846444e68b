"""The anchors' ranging schedule (PnPLoc §II-C, Fig. 5): pipelined two-way ranging in TDMA
slots.

Anchors take turns as initiator. An initiator's POLL names its responders and their slots;
each responder sends its RESPONSE in its slot, one slot stays free for an anchor that is
joining, and one FINAL closes the cycle, so a cycle with k responders is k exchanges in
k + 3 slots (POLL, k RESPONSEs, the free slot, FINAL). A round is every anchor's cycle once;
a tag that hears them all gets one set of TDoAs per round, so the round sets its update rate.
Times are seconds from the start of the round.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fgloc.core.errors import ConfigError

DEFAULT_SLOT_S = 2e-3  # a DW1000 frame, the microcontroller's turnaround and a guard
DEFAULT_MAX_RESPONDERS = 8


@dataclass(frozen=True)
class Cycle:
    """One initiator's turn: when its POLL, each RESPONSE, the free slot and its FINAL go."""

    initiator: str
    responders: tuple[str, ...]
    poll_s: float
    response_s: tuple[float, ...]
    free_slot_s: float
    final_s: float
    end_s: float


@dataclass(frozen=True)
class Schedule:
    cycles: tuple[Cycle, ...]
    slot_s: float

    @property
    def round_s(self) -> float:
        return self.cycles[-1].end_s if self.cycles else 0.0

    @property
    def update_hz(self) -> float:
        """Position updates per second for a tag that overhears every cycle."""
        return 1.0 / self.round_s if self.round_s > 0 else 0.0

    @property
    def pairs(self) -> tuple[tuple[str, str], ...]:
        """The (initiator, responder) exchanges of a round, in time order."""
        return tuple((c.initiator, r) for c in self.cycles for r in c.responders)

    def slots_of(self, anchor: str) -> list[tuple[float, str]]:
        """(start time, what it sends) of every slot in which `anchor` transmits."""
        out: list[tuple[float, str]] = []
        for c in self.cycles:
            if c.initiator == anchor:
                out += [(c.poll_s, f"POLL {'/'.join(c.responders)}"), (c.final_s, "FINAL")]
            out += [
                (t, f"RESPONSE to {c.initiator}")
                for r, t in zip(c.responders, c.response_s, strict=True)
                if r == anchor
            ]
        return sorted(out)


def ranging_schedule(
    reach: Mapping[str, set[str]],
    anchor_xyz: Mapping[str, tuple[float, float, float]],
    slot_s: float = DEFAULT_SLOT_S,
    max_responders: int = DEFAULT_MAX_RESPONDERS,
) -> Schedule:
    """A round in which each anchor initiates once (in name order) and polls the anchors it
    reaches (`reach[a]`, nearest first, at most `max_responders`). A pair both of whose ends
    reach each other is ranged from both sides: two exchanges, two TDoAs for the tag."""
    if slot_s <= 0 or max_responders < 1:
        raise ConfigError("a schedule needs slot_s > 0 and max_responders >= 1")
    cycles: list[Cycle] = []
    t = 0.0
    for initiator in sorted(anchor_xyz):
        here = np.asarray(anchor_xyz[initiator], dtype=float)
        heard = sorted(
            (b for b in reach.get(initiator, set()) if b != initiator and b in anchor_xyz),
            key=lambda b: (float(np.linalg.norm(np.asarray(anchor_xyz[b]) - here)), b),
        )[:max_responders]
        k = len(heard)
        responses = tuple(t + (i + 1) * slot_s for i in range(k))
        cycles.append(
            Cycle(
                initiator,
                tuple(heard),
                poll_s=t,
                response_s=responses,
                free_slot_s=t + (k + 1) * slot_s,
                final_s=t + (k + 2) * slot_s,
                end_s=t + (k + 3) * slot_s,
            )
        )
        t += (k + 3) * slot_s
    return Schedule(tuple(cycles), slot_s)
