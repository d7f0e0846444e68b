"""The maths of fgloc: one measurement model per module, each a pure residual with its Jacobians,
plus the builder that turns one measurement into a GTSAM factor (native wherever GTSAM has one).

No I/O and no configuration here: callers pass keys, times, values and noise models.
"""

from factors.altitude import altitude_factor, altitude_residual
from factors.biased_range import biased_range_factor, biased_range_residual
from factors.cv_range import RangeEnd, cv_range_factor, cv_range_residual, end_position
from factors.fix import fix_factor, fix_residual
from factors.motion_prior import (
    motion_prior_covariance,
    motion_prior_factor,
    motion_prior_residual,
)
from factors.noise import (
    RobustKernel,
    asymmetric_huber_weight,
    huber_cost,
    huber_weight,
    huber_weights,
    kernel_weight,
    robust_noise,
)
from factors.ou_motion import ou_motion_covariance, ou_motion_factor, ou_motion_residual

__all__ = [
    "RangeEnd",
    "RobustKernel",
    "altitude_factor",
    "altitude_residual",
    "asymmetric_huber_weight",
    "biased_range_factor",
    "biased_range_residual",
    "cv_range_factor",
    "cv_range_residual",
    "end_position",
    "fix_factor",
    "fix_residual",
    "huber_cost",
    "huber_weight",
    "huber_weights",
    "kernel_weight",
    "motion_prior_covariance",
    "motion_prior_factor",
    "motion_prior_residual",
    "ou_motion_covariance",
    "ou_motion_factor",
    "ou_motion_residual",
    "robust_noise",
]
