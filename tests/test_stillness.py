"""Still or moving, decided on a node's ranges (`initialize.static_or_moving`, shared by
entry and `fgloc.estimator.stillness`)."""

import numpy as np

from fgloc.core.config import InitConfig
from fgloc.estimator.initialize import Aperture, static_or_moving


def _aperture(velocity: np.ndarray, seed: int = 0) -> Aperture:
    """Ranges over 8 s at 10 Hz from four ends around a node at the origin moving at
    `velocity`, sigma 0.1 m."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0, 0.1)
    ends = np.array([[20.0, 0, 0], [0, 20.0, 0], [-20.0, 0, 0], [0, -20.0, 0]])
    c = ends[np.arange(len(t)) % 4]
    p = t[:, None] * velocity[None, :]
    r = np.linalg.norm(c - p, axis=1) + rng.normal(0.0, 0.1, len(t))
    return Aperture(t, c, r, np.full(len(t), 0.1))


def test_a_standing_node_is_still() -> None:
    still, moving, moves = static_or_moving(_aperture(np.zeros(3)), 4.0, 0.0, InitConfig())
    assert still is not None and moving is not None and not moves
    assert np.linalg.norm(still.world_p[:2]) < 0.1


def test_a_walking_node_moves() -> None:
    _, moving, moves = static_or_moving(
        _aperture(np.array([1.0, 0.0, 0.0])), 4.0, 0.0, InitConfig()
    )
    assert moves and moving is not None
    assert abs(moving.world_v[0] - 1.0) < 0.1
