"""Does a node's fix agree with where the node is? (fgloc issue 24: a UAV whose GPS jumps
20 m for 5 s must be detected, reported, and kept from pulling the UAV and its nodes.)

A fix minus the node's predicted position is its innovation: the fix's wandering bias (slow)
plus white noise plus the prediction's own error. Neither the bias nor the spread is known
beforehand (a receiver's bias wanders by metres, its white noise is a few decimetres), so
both are estimated per node from its recent accepted innovations (`fix.jump_window_s`): the
level is their median, the scale their median absolute deviation about it (horizontal,
floored at `fix.white_sigma_m`). A fix whose innovation is more than `fix.jump_level` scales
from the level is a jump: it is set aside (counted; the node's status says when and how far,
`checks.fix_jump`), and it does not move the level. A jump that lasts `fix.jump_hold_s` is
taken as the receiver's new level: its fixes are used again (a bias that stepped for good,
or a node the ranges had let drift), and the status says so.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.config import FixConfig
from fgloc.core.timebase import elapsed_exceeds, elapsed_reaches

MIN_SAMPLES = 10  # accepted innovations before a node's fixes are judged


@dataclass
class _Node:
    accepted: deque[tuple[float, np.ndarray]] = field(default_factory=deque)
    jump_since: float | None = None  # the first fix of the ongoing jump
    jumps: int = 0


@dataclass(frozen=True)
class Jump:
    """A fix off its node's level: how far (m, horizontal) and in scales."""

    t: float
    offset_m: float
    scales: float
    since_t: float


class FixCheck:
    def __init__(self, config: FixConfig) -> None:
        self.config = config
        self._nodes: dict[str, _Node] = {}

    def judge(self, node_id: str, t: float, innovation: np.ndarray) -> Jump | None:
        """One fix's innovation (fix minus predicted position, xyz): a `Jump` if it is one
        and is set aside, else None (it is used, and joins the level)."""
        cfg, node = self.config, self._nodes.setdefault(node_id, _Node())
        # the level is of the window before an ongoing jump: it is what the jump is off
        ref = t if node.jump_since is None else node.jump_since
        while node.accepted and elapsed_exceeds(node.accepted[0][0], ref, cfg.jump_window_s):
            node.accepted.popleft()
        jump = self._off_level(node, t, innovation)
        if jump is None:
            node.jump_since = None
            node.accepted.append((t, innovation[:2].copy()))
            return None
        if node.jump_since is None:
            node.jump_since, node.jumps = t, node.jumps + 1
        if elapsed_reaches(node.jump_since, t, cfg.jump_hold_s):
            # held this long: the receiver's new level, not a jump
            node.accepted.clear()
            node.jump_since = None
            node.accepted.append((t, innovation[:2].copy()))
            return None
        return Jump(t, jump[0], jump[1], node.jump_since)

    def _off_level(
        self, node: _Node, t: float, innovation: np.ndarray
    ) -> tuple[float, float] | None:
        if len(node.accepted) < MIN_SAMPLES:
            return None
        past = np.array([v for _, v in node.accepted])
        level = np.median(past, axis=0)
        spread = np.linalg.norm(past - level, axis=1)
        # the median distance of a 2-D Gaussian is 1.1774 sigma per axis
        scale = max(float(np.median(spread)) / 1.1774, self.config.white_sigma_m)
        offset = float(np.linalg.norm(innovation[:2] - level))
        if offset > self.config.jump_level * scale:
            return offset, offset / scale
        return None

    def jumps(self, node_id: str) -> int:
        node = self._nodes.get(node_id)
        return node.jumps if node else 0

    def forget(self, node_id: str) -> None:
        """The node's chain was dropped: its level is of an estimate that is gone."""
        self._nodes.pop(node_id, None)
