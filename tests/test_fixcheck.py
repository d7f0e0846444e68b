"""The fix check (`fgloc.estimator.fixcheck`): a GPS that jumps is set aside and reported,
a wandering bias and white noise are not, and a jump that lasts becomes the new level."""

from __future__ import annotations

import numpy as np

from fgloc.core.config import FixConfig
from fgloc.estimator.fixcheck import FixCheck
from tests.helpers import gauss_markov_fixes

RATE_HZ = 5.0


def _wander(rng: np.random.Generator, n: int) -> np.ndarray:
    """Innovations of a receiver whose bias wanders (Gauss-Markov, 2.5 m over 60 s) with
    0.3 m of white noise: the typical profile's GPS."""
    return gauss_markov_fixes(rng, n, 1.0 / RATE_HZ, 2.5, 60.0, 0.3)


def _judge(check: FixCheck, innovations: np.ndarray) -> list[bool]:
    return [check.judge("uav", k / RATE_HZ, v) is not None for k, v in enumerate(innovations)]


def test_a_wandering_bias_is_never_a_jump() -> None:
    for seed in range(5):
        flagged = _judge(FixCheck(FixConfig()), _wander(np.random.default_rng(seed), 3000))
        assert not any(flagged)  # 10 minutes of fixes each


def test_a_20_m_jump_for_5_s_is_set_aside_each_fix_and_counted_once() -> None:
    rng = np.random.default_rng(7)
    innovations = _wander(rng, 300)
    innovations[150:175] += (20.0, 0.0, 0.0)  # 5 s at 5 Hz
    check = FixCheck(FixConfig())
    flagged = _judge(check, innovations)
    assert all(flagged[150:175]) and not any(flagged[:150]) and not any(flagged[175:])
    assert check.jumps("uav") == 1
    jump = check.judge("uav", 60.0, innovations[-1] + (20.0, 0.0, 0.0))
    assert jump is not None and 19.0 < jump.offset_m < 21.0 and check.jumps("uav") == 2


def test_a_jump_that_lasts_becomes_the_new_level() -> None:
    innovations = _wander(np.random.default_rng(3), 400)
    innovations[150:] += (20.0, 0.0, 0.0)
    flagged = _judge(FixCheck(FixConfig(jump_hold_s=15.0)), innovations)
    assert all(flagged[150:225]) and not any(flagged[226:])
