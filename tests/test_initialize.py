"""The location-velocity solver (TrackIO eq. 2 with eq. 3) against known solutions."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.estimator.initialize import Aperture, solve_lv


def _uav_path(t: np.ndarray, wavy: bool = True) -> np.ndarray:
    y = -10.0 + (5.0 * np.sin(2 * np.pi * 5.0 * t / 30.0) if wavy else 0.0)
    return np.column_stack([10.0 + 5.0 * t, y * np.ones_like(t), 8.0 + 0 * t])


def _aperture(
    p0: np.ndarray,
    v: np.ndarray,
    t_ref: float,
    wavy: bool = True,
    seed: int = 0,
    sigma: float = 0.05,
) -> Aperture:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 4.0, 1.0 / 6.0)
    c = _uav_path(t, wavy)
    r = np.linalg.norm(p0 + np.outer(t - t_ref, v) - c, axis=1) + rng.normal(0, sigma, len(t))
    return Aperture(t, c, r, np.full(len(t), 0.1))


@pytest.mark.parametrize("squared", [False, True])
def test_recovers_position_and_velocity_of_a_walker(squared: bool) -> None:
    p0, v = np.array([20.0, 8.0, 7.6]), np.array([1.3, 0.4, 0.0])
    sol = solve_lv(
        _aperture(p0, v, 2.0),
        2.0,
        z_fixed=7.6,
        squared=squared,
        vel_sigma_mps=1.5,
        max_speed_mps=3.5,
    )
    assert sol is not None
    assert np.linalg.norm(sol.world_p[:2] - p0[:2]) < 0.5
    assert np.linalg.norm(sol.world_v[:2] - v[:2]) < 0.4
    assert sol.rms_sigmas < 2.0


def test_static_solution_of_a_standing_node() -> None:
    p0 = np.array([30.0, 15.0, 7.6])
    sol = solve_lv(_aperture(p0, np.zeros(3), 2.0), 2.0, z_fixed=7.6, static=True)
    assert sol is not None and not sol.ambiguous
    assert np.linalg.norm(sol.world_p[:2] - p0[:2]) < 0.3
    assert np.allclose(sol.world_v, 0.0)
    assert sol.sigma_p_m < 0.5


def test_three_dimensional_solution_without_a_known_floor() -> None:
    p0 = np.array([25.0, 12.0, 3.0])
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 6.0, 1.0 / 6.0)
    c = np.column_stack([10 + 5 * t, -10 + 5 * np.sin(t), 8 + 4 * np.sin(0.7 * t)])
    r = np.linalg.norm(p0 - c, axis=1) + rng.normal(0, 0.03, len(t))
    sol = solve_lv(Aperture(t, c, r, np.full(len(t), 0.05)), 3.0, static=True, guess_p=p0 + 2)
    assert sol is not None
    assert np.linalg.norm(sol.world_p - p0) < 0.5


def test_mirror_across_a_straight_flight_line_is_reported_ambiguous() -> None:
    p0 = np.array([22.0, 8.0, 8.0])  # the UAV flies y = -10 at the node's height
    sol = solve_lv(_aperture(p0, np.zeros(3), 2.0, wavy=False), 2.0, z_fixed=8.0, static=True)
    assert sol is not None and sol.ambiguous
    assert sol.runner_up_p is not None
    mirrored = {round(sol.world_p[1]), round(sol.runner_up_p[1])}
    assert mirrored == {8, -28}


def test_too_few_ranges_give_no_solution() -> None:
    ap = _aperture(np.array([20.0, 8.0, 7.6]), np.zeros(3), 2.0)
    short = Aperture(ap.t_s[:3], ap.world_c[:3], ap.range_m[:3], ap.sigma_m[:3])
    assert solve_lv(short, 0.3, z_fixed=7.6) is None
