"""A peer measurement (Locate3D §2.1, §2.3): node a measured node b's range and, where b is in
a's antenna's field of view, its angle of arrival in a's body frame, with a's orientation
unknown. Both ends are Pose3 states, so position and orientation are estimated together
(the paper's reference-frame transformation, done in the graph).

    e_bearing = Unit3(a_R_world (p_b - p_a)) ⊖ u_measured        [rad, 2]
    e_range   = |p_b - p_a| - range_measured                      [m]

Both are GTSAM's own factors (native C++, no Python per evaluation): BearingRangeFactorPose3
with angles, RangeFactorPose3 without. The measured unit vector from azimuth and elevation
is the log format's: [cos(el) cos(az), cos(el) sin(az), sin(el)] in a's body axes.
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.noise import RobustKernel, robust_noise


def body_unit(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """The unit vector (body axes) of an angle of arrival."""
    ce = np.cos(elevation_rad)
    return np.array([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad)])


def angles_of(body_u: np.ndarray) -> tuple[float, float]:
    """Azimuth and elevation (rad) of a body-frame direction."""
    x, y, z = np.asarray(body_u, dtype=float) / np.linalg.norm(body_u)
    return float(np.arctan2(y, x)), float(np.arcsin(np.clip(z, -1.0, 1.0)))


def peer_factor(
    key_a: int,
    key_b: int,
    range_m: float,
    azimuth_rad: float | None,
    elevation_rad: float | None,
    sigma_range_m: float,
    sigma_angle_rad: float,
    kernel: tuple[RobustKernel, float] | None = None,
) -> gtsam.NonlinearFactor:
    """A native factor between the two Pose3 keys: bearing and range where both angles are
    given, range only otherwise."""
    if azimuth_rad is None or elevation_rad is None:
        noise = (
            robust_noise(sigma_range_m, *kernel)
            if kernel
            else gtsam.noiseModel.Isotropic.Sigma(1, sigma_range_m)
        )
        return gtsam.RangeFactorPose3(key_a, key_b, range_m, noise)
    sigmas = np.array([sigma_angle_rad, sigma_angle_rad, sigma_range_m])
    noise3 = (
        robust_noise(sigmas, kernel[0], kernel[1], dim=3)
        if kernel
        else gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    )
    bearing = gtsam.Unit3(body_unit(azimuth_rad, elevation_rad))
    return gtsam.BearingRangeFactorPose3(key_a, key_b, bearing, range_m, noise3)
