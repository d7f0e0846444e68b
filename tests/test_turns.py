"""Turn labels from the truth and the turn benchmark's scoring."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from fgloc.measurements import Truth
from fgloc.sim.trajectories import Polyline
from fgloc.sim.turns import turn_times


def test_the_corners_of_a_walk_are_its_turns() -> None:
    walk = Polyline(((0.0, 0.0), (10.0, 0.0), (10.0, 10.0)), 1.0, 1.0, closed=False, bob_m=0.0)
    t = np.arange(0.0, 19.9, 0.1)
    truth = [Truth(float(s), "w", tuple(p)) for s, p in zip(t, walk.positions(t), strict=True)]
    turns = turn_times(truth)["w"]
    assert len(turns) == 1 and abs(turns[0] - 10.0) < 1.0  # the corner at 10 m, 1 m/s


def test_standing_still_and_walking_straight_have_no_turns() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    straight = [Truth(float(s), "a", (float(s), 0.0, 1.0)) for s in t]
    still = [Truth(float(s), "b", (3.0, 4.0, 1.0)) for s in t]
    assert turn_times(straight + still) == {"a": [], "b": []}


def test_bench_turns_prints_recall_and_false_alarms() -> None:
    from fgloc.cli import app

    res = CliRunner().invoke(
        app, ["bench", "turns", "--seeds", "1", "--duration", "20", "--radio", "typical"]
    )
    assert res.exit_code == 0, res.output
    row = next(line.split() for line in res.output.splitlines() if line.startswith("typical"))
    assert int(row[1]) > 0 and row[2].endswith("%")
