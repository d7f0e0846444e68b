"""Virtual anchors in the network solve (issue 27 item 1): `fix` records hold their nodes
with their σ, camera tracks are registered to a moving network's trajectories and become
fixes, what is not used is counted, and the medium network's error falls as virtual anchors
are added (Fig. 18b)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from fgloc.bench.virtual_curve import format_curve, virtual_curve
from fgloc.core.records import CameraTrack, Fix, Record
from fgloc.sim.locate3d import small_scenario
from fgloc.systems.locate3d.network import solve_epochs, solve_network


def _errors(result, truth) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array([np.linalg.norm(np.subtract(e.xyz, truth[e.id])) for e in result.estimates])


def test_fixes_put_a_network_without_anchors_in_the_world() -> None:
    sim = small_scenario(seed=2, n_anchors=0)
    truth = {n: p.translation() for n, p in sim.poses.items()}
    alone = solve_network(sim.records)
    assert {e.extra["frame"] for e in alone.estimates} == {"local:0"}
    rng = np.random.default_rng(0)
    fixes: list[Record] = [
        Fix(0.0, n, tuple(float(v) for v in truth[n] + rng.normal(0, 0.05, 3)), 0.05)
        for n in ("n1", "n4", "n7")
    ]
    held = solve_network(sim.records + fixes)
    assert {e.extra["frame"] for e in held.estimates} == {"world"}
    assert all(e.extra["determined"] for e in held.estimates)
    assert np.median(_errors(held, truth)) < 0.2
    assert held.counts["nodes held by fix records (virtual anchors)"] == 3
    assert held.counts["fix records used"] == 3


def test_fixes_and_tracks_it_cannot_use_are_counted() -> None:
    sim = small_scenario(seed=3)
    extra: list[Record] = [
        Fix(0.0, "nobody", (1.0, 2.0, 0.0), 0.1),
        Fix(0.0, sim.anchors[0], (1.0, 2.0, 0.0), 0.1),
        CameraTrack(0.0, "cam", "t1", (1.0, 1.0, 1.0)),
    ]
    plain = solve_network(sim.records)
    result = solve_network(sim.records + extra)
    assert result.counts["unused: fix of a node no peer record ranges (or of an anchor)"] == 2
    assert result.counts["unused: camera_track (registered only over epochs: solve_epochs)"] == 1
    assert [e.xyz for e in result.estimates] == [e.xyz for e in plain.estimates]


def test_camera_tracks_of_walkers_are_registered_and_hold_the_network() -> None:
    sim = small_scenario(seed=5, n_anchors=0, epochs=40, walkers=3)
    rng = np.random.default_rng(1)
    walkers = ["n1", "n2", "n3"]  # the first three walk when there are no anchors
    tracks: list[Record] = [
        CameraTrack(
            t.t,
            "cam1",
            f"track{7 + walkers.index(t.id)}",
            tuple(float(v) for v in np.add(t.xyz, rng.normal(0, 0.08, 3))),
            0.08,
        )
        for t in sim.truth
        if t.id in walkers
    ]
    counts: Counter[str] = Counter()
    results = solve_epochs(sim.records + tracks, counts=counts)
    assert counts["camera tracks registered to nodes (virtual anchors)"] == 3
    truth = {(t.t, t.id): t.xyz for t in sim.truth}
    estimates = [e for r in results for e in r.estimates]
    assert {e.extra["frame"] for e in estimates} == {"world"}
    err = [np.linalg.norm(np.subtract(e.xyz, truth[(e.t, e.id)])) for e in estimates]
    assert np.median(err) < 0.25  # measured 0.12 m


def test_the_medium_networks_error_falls_with_virtual_anchors() -> None:
    points = virtual_curve([1], [0, 50])
    none, fifty = points
    assert fifty.used == 50 and none.used == 0
    assert np.median(fifty.error_m) < 0.8 * np.median(none.error_m)
    text = format_curve(points).splitlines()
    assert [line.split()[0] for line in text[-2:]] == ["0", "50"]
