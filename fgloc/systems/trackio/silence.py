"""Sources that go quiet: a UAV whose GPS stops, a ground beacon nobody ranges any more.

Neither stops the tracker (a UAV without fixes keeps its beacons, a node its other links),
but a user must be told. A source is silent when nothing came from it for `gap_s` while the
log went on; each silence is reported when it ends (with its span) or, if it has not ended,
as ongoing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fgloc.core.timebase import elapsed_exceeds

MAX_KEPT = 20  # ended silences kept per monitor (the count goes on)


@dataclass
class Silence:
    what: str  # "fix", "range to anchor": what stopped coming
    gap_s: float = 5.0
    last_t: dict[str, float] = field(default_factory=dict)
    ended: list[tuple[str, float, float]] = field(default_factory=list)
    count: int = 0
    newest_t: float = float("-inf")

    def heard(self, source: str, t_s: float) -> None:
        last = self.last_t.get(source)
        if last is not None and elapsed_exceeds(last, t_s, self.gap_s):
            self.count += 1
            if len(self.ended) < MAX_KEPT:
                self.ended.append((source, last, t_s))
        if last is None or t_s > last:
            self.last_t[source] = t_s
        self.newest_t = max(self.newest_t, t_s)

    def seen(self, t_s: float) -> None:
        """The log's clock moved on (any record)."""
        self.newest_t = max(self.newest_t, t_s)

    def messages(self) -> list[str]:
        out = [
            f"no {self.what} from '{s}' from t={a:.1f} to {b:.1f} s ({b - a:.1f} s)"
            for s, a, b in self.ended
        ]
        if self.count > len(self.ended):
            out.append(f"... {self.count - len(self.ended)} more gaps of {self.what}s")
        out += [
            f"no {self.what} from '{s}' since t={t:.1f} s ({self.newest_t - t:.1f} s)"
            for s, t in sorted(self.last_t.items())
            if elapsed_exceeds(t, self.newest_t, self.gap_s)
        ]
        return out
