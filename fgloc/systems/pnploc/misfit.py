"""A tag whose TDoAs stopped fitting its state re-enters (PnPLoc in the graph; fgloc issue
24 item 2), as the tag filter does (`tag.MISFIT_UPDATES`).

A tag's state can leave its TDoAs behind (a turn missed, an entry gone wrong): the gate
then drops nearly every TDoA, nothing pulls the state back, and it coasts off at its last
velocity, tens of metres a minute, reported as tracking. Each round of a tag's TDoAs
(`online.round_period_s`) that keeps fewer than `MIN_KEPT_SHARE` of them through the gate
is a misfit; after `MISFIT_ROUNDS` in a row the tag's chain is dropped and it waits to enter
afresh from its TDoAs (the last `ENTRY_WINDOW_S` of them, buffered), counted and said in its
status.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from fgloc.core.records import Tdoa
from fgloc.estimator.pending import PendingNode
from fgloc.estimator.policy import Host
from fgloc.estimator.selfcheck import reopen
from fgloc.systems.pnploc.entry import ENTRY_WINDOW_S

MIN_KEPT_SHARE = 0.2  # a round keeping fewer of its TDoAs than this does not fit ...
MISFIT_ROUNDS = 5  # ... and after this many in a row the tag enters afresh
COUNT = "tags re-entered: their TDoAs stopped fitting (rounds that kept under 20 % of them)"


@dataclass
class _Round:
    t0: float
    heard: int = 0
    kept: int = 0
    misfits: int = 0  # rounds in a row before this one


@dataclass
class Misfits:
    """Each tracked tag's rounds of TDoAs, and its recent TDoAs for a new entry."""

    rounds: dict[str, _Round] = field(default_factory=dict)
    recent: dict[str, deque[tuple[float, Tdoa]]] = field(default_factory=dict)

    def observe(self, rec: Tdoa, kept: bool, period_s: float) -> bool:
        """One TDoA of a tracked tag through the gate; True when its tag has just misfit
        `MISFIT_ROUNDS` rounds in a row."""
        recent = self.recent.setdefault(rec.tag, deque())
        recent.append((rec.t, rec))
        while recent[0][0] < rec.t - ENTRY_WINDOW_S:
            recent.popleft()
        r = self.rounds.setdefault(rec.tag, _Round(rec.t))
        r.heard += 1
        r.kept += int(kept)
        if rec.t - r.t0 < period_s:
            return False
        misfits = r.misfits + 1 if r.kept < MIN_KEPT_SHARE * r.heard else 0
        self.rounds[rec.tag] = _Round(rec.t, misfits=misfits)
        return misfits >= MISFIT_ROUNDS

    def reenter(self, host: Host, tag: str, t: float) -> PendingNode:
        """The tag's chain dropped; it is pending, its recent TDoAs buffered for its entry
        (taken before the plug-ins retire it, which forgets them)."""
        recent = self.recent.pop(tag, deque())
        host.tracking_since.pop(tag, None)
        reason = (
            f"re-entering: {MISFIT_ROUNDS} rounds in a row kept under "
            f"{MIN_KEPT_SHARE:.0%} of its TDoAs (its state no longer fitted them)"
        )
        node = reopen(host, tag, t, reason)
        node.tdoas.extend(recent)
        host.counts[COUNT] += 1
        return node

    def forget(self, tag: str) -> None:
        self.rounds.pop(tag, None)
        self.recent.pop(tag, None)
