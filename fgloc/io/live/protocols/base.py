"""What every device protocol shares: the decoder interface, its frame error, the decoded
reports, the source context, and the registry the protocol modules add themselves to."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

from fgloc.core.errors import FglocError, RecordError
from fgloc.core.records import Anchor, Fix, Range, Record
from fgloc.io.live.mapping import Device, Mapping
from fgloc.io.logformat import DEFAULT_LIMITS, PlausibilityLimits, check_limits

DETECT_S = 1.0
SNIFF_BYTES = 4096
MIN_UNEXPLAINED = 32  # bytes that are neither frames nor the device's other output
MAX_DISTANCE_M = 1e5
MAX_COORD_M = 1e7


class FrameError(FglocError):
    """One frame from a device is malformed: the reason says where."""


@dataclass(frozen=True)
class Ranged:
    """One device heard by the reporting device: its ID, position (as configured in it) and
    the distance to it, m, with the device's quality factor."""

    device: str
    xyz: tuple[float, float, float] | None
    distance_m: float
    qf: int = 100


@dataclass(frozen=True)
class DeviceReport:
    """What one frame of a DWM1001 says: the distances it measured and its own position."""

    ranged: tuple[Ranged, ...] = ()
    pos: tuple[float, float, float] | None = None
    pos_qf: int = 0


def finite(value: float, what: str, limit: float = MAX_COORD_M) -> float:
    if not math.isfinite(value) or abs(value) > limit:
        raise FrameError(f"{what} out of range ({value})")
    return value


@dataclass
class SourceContext:
    """What a decoder knows about its source: its name, its device and the run's mapping."""

    name: str
    mapping: Mapping = field(default_factory=Mapping)
    device: Device | None = None
    anchors_seen: set[str] = field(default_factory=set)  # shared by every source of a run
    limits: PlausibilityLimits = DEFAULT_LIMITS  # the bands a record must lie in


class Decoder:
    """Base of the protocols: counting, protocol detection, and DWM reports as records."""

    name = "base"
    start_bytes = b""  # sent when the link (re)connects
    poll_bytes = b""  # sent every poll_period_s (a request/response protocol)
    poll_period_s = 0.0
    needs_device = False  # its frames do not name the device that measured them
    report_is_round = False  # each frame is a device's whole ranging round (close it at once)

    def __init__(self, ctx: SourceContext) -> None:
        self.ctx = ctx
        self.counts: Counter[str] = Counter()
        self.problem: str | None = None  # set when the source is found to speak otherwise
        self._first_t: float | None = None
        self._sniff = bytearray()
        self._stopped = False
        self._unexplained_at_connect = 0

    # -- what every protocol implements
    def _feed(self, data: bytes, t: float) -> list[Record]:
        raise NotImplementedError

    def _drop_partial(self) -> bool:
        """Drop a half-received frame; True if there was one."""
        raise NotImplementedError

    def _pending_bytes(self) -> int:
        """Bytes held for a frame not yet complete."""
        raise NotImplementedError

    def _unexplained(self) -> int:
        return self.counts["garbage_bytes"] + self.counts["bad_frame_bytes"]

    @classmethod
    def looks_like(cls, data: bytes) -> bool:
        """Whether these bytes are plainly this protocol (for naming a wrong protocol)."""
        raise NotImplementedError

    # -- common
    def feed(self, data: bytes, t: float) -> list[Record]:
        """The records completed by `data`; never raises on the bytes' content."""
        self.counts["bytes"] += len(data)
        if self._stopped:
            self.counts["bytes_not_parsed"] += len(data)
            return []
        if self._first_t is None:
            self._first_t = t
        if len(self._sniff) < SNIFF_BYTES:
            self._sniff += data[: SNIFF_BYTES - len(self._sniff)]
        records = self._feed(data, t)
        unexplained = self._unexplained() + self._pending_bytes()
        if (
            not self.counts["frames_since_connect"]
            and t - self._first_t >= DETECT_S
            and unexplained - self._unexplained_at_connect >= MIN_UNEXPLAINED
        ):
            self._detect()
        return records

    def frame_ok(self) -> None:
        self.counts["frames"] += 1
        self.counts["frames_since_connect"] += 1

    def frame_bad(self, err: FrameError, nbytes: int = 0) -> None:
        self.counts["bad_frames"] += 1
        self.counts["bad_frame_bytes"] += nbytes
        self.counts[f"bad: {str(err)[:60]}"] += 1

    def plausible(self, record: Record) -> bool:
        """Whether `record` lies in the context's bands; if not, it is counted a bad frame."""
        try:
            check_limits(record, self.ctx.limits)
        except RecordError as err:
            self.frame_bad(FrameError(str(err)))
            return False
        return True

    def reset(self) -> None:
        """The link came back: resynchronize, and judge the protocol afresh."""
        if self._drop_partial():
            self.counts["partial"] += 1
        self._first_t, self._sniff = None, bytearray()
        self.counts["frames_since_connect"] = 0
        self._unexplained_at_connect = self._unexplained()
        self._stopped = False
        self.problem = None

    def _detect(self) -> None:
        others = [p for p in PROTOCOLS.values() if p.name != self.name]
        sniff = bytes(self._sniff)
        spoken = [p.name for p in others if p.looks_like(sniff)]
        if spoken:
            self.problem = (
                f"{self.ctx.name}: the device speaks {spoken[0]}, not {self.name}; its bytes are "
                "captured but not parsed (start fgloc with --protocol " + spoken[0] + ")"
            )
            self._stopped = True
        else:
            self.problem = (
                f"{self.ctx.name}: no valid {self.name} frame in {DETECT_S:g} s of data: "
                "a wrong baud rate, or a different protocol"
            )
        self.counts["protocol_problems"] += 1
        self._first_t = math.inf  # judged once per connection

    def records_of(self, report: DeviceReport, t: float) -> list[Record]:
        """A DWM1001 report as records: anchors (once), ranges, and the device's own fix."""
        me = self.ctx.device
        if me is None:
            self.counts["no_device"] += 1
            return []
        out: list[Record] = []
        mapping = self.ctx.mapping
        for r in report.ranged:
            dev = mapping.device(r.device)
            if dev is None:
                self.counts["unmapped_devices"] += 1
                continue
            if dev.anchor and r.xyz is not None and dev.node not in self.ctx.anchors_seen:
                anchor = Anchor(dev.node, r.xyz, mapping.anchor_sigma_m)
                if self.plausible(anchor):
                    self.ctx.anchors_seen.add(dev.node)
                    out.append(anchor)
            if dev.node == me.node:
                self.counts["self_ranges"] += 1
                continue
            out.append(Range(t, me.node, dev.node, r.distance_m, dev.sigma))
        if report.pos is not None and report.pos_qf > 0 and not me.anchor:
            out.append(Fix(t, me.node, report.pos, mapping.fix_sigma_m))
        return [rec for rec in out if isinstance(rec, Anchor) or self.plausible(rec)]


PROTOCOLS: dict[str, type[Decoder]] = {}


def register(cls: type[Decoder]) -> type[Decoder]:
    PROTOCOLS[cls.name] = cls
    return cls
