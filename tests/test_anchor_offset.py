"""TrackIO's anchor check (`fgloc.systems.trackio.anchor_offset`): a beacon whose survey is
off is found with its offset estimated, NLOS on it is an excess and not an offset, and
beacons that are where they were surveyed are not flagged."""

from __future__ import annotations

import numpy as np

from fgloc.systems.trackio.anchor_offset import AnchorOffsets, Offset

BEACONS = {"b1": (22.5, -24.5), "b2": (27.5, -24.5), "b3": (27.5, -19.5), "b4": (22.5, -19.5)}


def _fly(
    offsets: AnchorOffsets,
    rng: np.random.Generator,
    survey_error: dict[str, tuple[float, float]],
    excess: dict[str, float],
) -> dict[str, Offset]:
    """A UAV flying 30 m along y = -10 at 5 m/s, ranging each beacon at 6 Hz for 30 s: each
    range's innovation against the surveyed beacon, with 0.1 m of noise; the anchors judged
    as the plug-in does."""
    found: dict[str, Offset] = {}
    for k in range(180):
        t = k / 6.0
        uav = np.array([10.0 + (5.0 * t) % 30.0, -10.0])
        for name, xy in BEACONS.items():
            e = np.array(survey_error.get(name, (0.0, 0.0)))
            surveyed = np.array(xy) + e
            u = (uav - surveyed) / np.linalg.norm(uav - surveyed)
            innovation = float(u @ e) + excess.get(name, 0.0) + rng.normal(0.0, 0.1)
            offsets.observe(name, t, u, innovation, 0.15)
        if offsets.due(t):
            found.update(offsets.judge())
    return found


def test_a_beacon_3_m_off_is_found_with_its_offset() -> None:
    offsets = AnchorOffsets()
    found = _fly(offsets, np.random.default_rng(1), {"b1": (3.0, 0.0)}, {})
    assert list(found) == ["b1"] and list(offsets.suspects) == ["b1"]
    e = offsets.suspects["b1"].world_e
    assert abs(e[0] - 3.0) < 0.3 and abs(e[1]) < 0.3


def test_beacons_where_surveyed_and_a_link_nlos_are_not_flagged() -> None:
    for seed in range(3):
        offsets = AnchorOffsets()
        assert _fly(offsets, np.random.default_rng(seed), {}, {"b2": 1.5}) == {}
        # the NLOS excess is the fit's common term, not an offset
        assert not offsets.suspects
