"""GTSAM keys of fgloc, in one place.

Anchors get `a<i>`; every keyframe of every node gets a position key `p<n>` and a velocity
key `v<n>` with one global counter n, so keys never collide across nodes or chains; the
wandering error of a node's absolute fixes gets `g<m>`, one per bias step; a point of a node
that another graph estimates (the UAV in a node's graph) gets `e<k>`, one per measurement;
a Locate3D node's pose gets `x<i>`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam

ANCHOR_CHAR = "a"
POSITION_CHAR = "p"
VELOCITY_CHAR = "v"
BIAS_CHAR = "g"
EXTERNAL_CHAR = "e"
POSE_CHAR = "x"  # a Locate3D node's Pose3 (position and orientation), one per node


def pose_key(index: int) -> int:
    return int(gtsam.symbol(POSE_CHAR, index))


@dataclass
class KeyAllocator:
    """Hands out keys and remembers which node each keyframe key belongs to."""

    next_anchor: int = 0
    next_keyframe: int = 0
    next_bias: int = 0
    next_external: int = 0
    owner: dict[int, str] = field(default_factory=dict)

    def anchor(self, node_id: str) -> int:
        key = int(gtsam.symbol(ANCHOR_CHAR, self.next_anchor))
        self.next_anchor += 1
        self.owner[key] = node_id
        return key

    def keyframe(self, node_id: str) -> tuple[int, int]:
        """A fresh (position key, velocity key) pair for one keyframe of `node_id`."""
        n = self.next_keyframe
        self.next_keyframe += 1
        key_p = int(gtsam.symbol(POSITION_CHAR, n))
        key_v = int(gtsam.symbol(VELOCITY_CHAR, n))
        self.owner[key_p] = node_id
        self.owner[key_v] = node_id
        return key_p, key_v

    def bias(self, node_id: str) -> int:
        """A fresh key for one step of the slowly wandering error of a node's fixes (GPS)."""
        key = int(gtsam.symbol(BIAS_CHAR, self.next_bias))
        self.next_bias += 1
        self.owner[key] = node_id
        return key

    def external(self) -> int:
        """A fresh key for one point of another graph's node (no owner kept: it is
        marginalised with its measurement, and nothing looks it up)."""
        key = int(gtsam.symbol(EXTERNAL_CHAR, self.next_external))
        self.next_external += 1
        return key

    def forget(self, keys: list[int]) -> None:
        for key in keys:
            self.owner.pop(key, None)
