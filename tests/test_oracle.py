"""The static-node oracle: it recovers static nodes from their ranges to true positions,
robustly, and never from the node's own truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgloc.bench.baselines.oracle import oracle_static_fits
from fgloc.core.records import Range, Record, Truth
from tests.helpers import anchors_square, simulated_testbed, static_ranges

NODE_P = (6.0, 13.0, 1.2)


def _square_log(outliers: float, seed: int = 1) -> tuple[list[Record], list[Truth]]:
    """A static node ranging four anchors at 5 Hz for 20 s; a share of ranges +5..20 m."""
    anchors = anchors_square()
    rng = np.random.default_rng(seed)
    ranges = static_ranges("n1", NODE_P, anchors, np.arange(0.0, 20.0, 0.2), 0.05, seed)
    records: list[Record] = [*anchors]
    for r in ranges:
        if isinstance(r, Range) and rng.random() < outliers:
            r = dataclasses.replace(r, range=r.range + float(rng.uniform(5.0, 20.0)))
        records.append(r)
    truth = [Truth(float(t), "n1", NODE_P, group="static") for t in np.arange(0.0, 20.0, 0.5)]
    return records, truth


def test_recovers_the_static_nodes_of_a_clean_testbed_log() -> None:
    sim = simulated_testbed(seed=3, duration_s=30.0, radio="clean")
    fits = {f.id: f for f in oracle_static_fits(sim.records, sim.truth)}
    static = {n.id for n in sim.nodes if n.group.endswith("static")}
    assert set(fits) == static  # walkers and the UAV are not fitted
    for f in fits.values():
        assert f.error_h_m < (0.1 if f.group == "hop1-static" else 0.2), f
        assert f.error_3d_m < 0.25 and f.ranges > 200
    assert fits["d1"].group == "hop2-static"  # placed from hop1 nodes' true tracks alone


def test_the_huber_loss_keeps_gross_outliers_out() -> None:
    records, truth = _square_log(outliers=0.1)
    robust = oracle_static_fits(records, truth)[0]
    plain = oracle_static_fits(records, truth, huber_k=None)[0]
    assert robust.error_h_m < 0.1 and robust.error_3d_m < 0.5  # anchors' heights span 2.1 m
    assert plain.error_h_m > 0.5 and plain.error_3d_m > 5 * robust.error_3d_m
    assert robust.inlier_share == pytest.approx(0.9 * 0.87, abs=0.06)  # |r| <= 1.5 sigma


def test_the_fit_never_reads_the_node_own_truth() -> None:
    records, truth = _square_log(outliers=0.0)
    shifted = [dataclasses.replace(t, xyz=(t.xyz[0] + 10.0, *t.xyz[1:])) for t in truth]
    a, b = oracle_static_fits(records, truth)[0], oracle_static_fits(records, shifted)[0]
    assert a.xyz == b.xyz
    assert a.error_h_m < 0.05 and b.error_h_m == pytest.approx(10.0, abs=0.05)
