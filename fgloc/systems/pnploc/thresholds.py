"""The technician's thresholds for placing the next anchor (PnPLoc §II-D, `plan.py`), in a
module of their own so that the CLI can give their defaults without loading the planner."""

from __future__ import annotations

import math
from dataclasses import dataclass

from fgloc.core.errors import ConfigError

CANDIDATE_Z_M = 2.2  # the middle of the 1.6-2.8 m the spaces' anchors are mounted at


@dataclass(frozen=True)
class Thresholds:
    """The technician's thresholds; the paper leaves their values to them (§II-D).

    - `t1_m` 1.5 m: at the apex of an edge of the spaces' 7-12 m anchor spacing, 1.5 m off
      the bisector keeps every angle of the new triangle within 12° (7 m) to 7° (12 m) of 60°.
    - `t2_m` 8 m: about the spacing wanted. Set near it, the band of a bisector becomes
      feasible from roughly the equilateral apex outwards, not at the middle of the edge.
    - `t3_dbm` −68 dBm: 25 m in line of sight in `RadioModel` (−40 − 20·log10 d), where it
      completes 99 % of exchanges; through two partitions (5 dB), 14 m.
    """

    t1_m: float = 1.5
    t2_m: float = 8.0
    t3_dbm: float = -68.0

    def __post_init__(self) -> None:
        values = (self.t1_m, self.t2_m, self.t3_dbm)
        if not all(math.isfinite(v) for v in values) or self.t1_m <= 0 or self.t2_m < 0:
            raise ConfigError("thresholds need T1 > 0 m, T2 >= 0 m and a finite T3 in dBm")
