"""`fgloc bench locate3d --methods blind,rounds`: the medium or city network whose
candidates say nothing of angles, planned in one go (blind: what `plan_edges` did before
issue 27) and in two rounds (`fgloc.systems.locate3d.rounds`). The second round's links are
measured half a second after the first's (the same epoch, fresh noise)."""

from __future__ import annotations

import time
from dataclasses import replace

from fgloc.core.records import Candidate, Record
from fgloc.sim.locate3d import NetworkScenario
from fgloc.systems.locate3d.plan import plan_edges
from fgloc.systems.locate3d.rounds import first_round, next_round


def rounds_records(
    sc: NetworkScenario, candidates: list[Candidate], method: str
) -> list[tuple[str, list[Record], float]]:
    """(row, the records measured, seconds planning took) for "blind", or for "round 1"
    and "rounds" (both rounds' records)."""
    blind = [replace(c, angle_ok=None) for c in candidates]
    start = time.perf_counter()
    if method == "blind":
        plan = plan_edges(blind, sc.anchors)
        plan_s = time.perf_counter() - start
        return [("blind", sc.records([(m.a, m.b) for m in plan.measures]), plan_s)]
    first = first_round(blind, sc.anchors)
    first_s = time.perf_counter() - start
    measured = sc.records([(m.a, m.b) for m in first.measures])
    start = time.perf_counter()
    anchors = {a: sc.where[sc.index[a]] for a in sc.anchors}
    second = next_round(blind, anchors, measured)
    plan_s = first_s + time.perf_counter() - start
    later = sc.later_round()
    peers: list[Record] = list(later.measure([(m.a, m.b) for m in second.plan.measures]))
    return [("round 1", measured, first_s), ("rounds", measured + peers, plan_s)]
