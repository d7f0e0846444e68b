"""A node's own tilt from its IMU (`attitude` records): roll and pitch, never yaw.

    e = Unit3(world_R_body · body_up_measured) ⊖ world_up                 [rad, 2]

where body_up_measured is the world's up seen in the body frame, Rx(roll)ᵀ Ry(pitch)ᵀ e_z:
independent of yaw, so the factor constrains the tilt alone. GTSAM's own AttitudeFactorPose3
(native) computes it.
"""

from __future__ import annotations

import gtsam
import numpy as np

WORLD_UP = np.array([0.0, 0.0, 1.0])


def body_up(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """The world's up direction in the axes of a body tilted by `roll` and `pitch`."""
    return np.asarray(gtsam.Rot3.Ypr(0.0, pitch_rad, roll_rad).unrotate(WORLD_UP))


def attitude_factor(
    key: int, roll_rad: float, pitch_rad: float, sigma_rad: float
) -> gtsam.NonlinearFactor:
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad)
    return gtsam.AttitudeFactorPose3(
        key, gtsam.Unit3(WORLD_UP), noise, gtsam.Unit3(body_up(roll_rad, pitch_rad))
    )
