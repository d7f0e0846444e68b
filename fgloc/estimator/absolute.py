"""What ties the nodes to the world: surveyed anchors (the first definition of an ID wins),
absolute fixes (a node enters from its first), and heights (buffered until the node
enters). A fix or height of an anchor is counted and not used."""

from __future__ import annotations

import numpy as np

from fgloc.core.records import Altitude, Anchor, Fix
from fgloc.core.results import NodeStatus
from fgloc.estimator.biaswalk import BiasWalk
from fgloc.estimator.fixcheck import FixCheck, Jump
from fgloc.estimator.geometry import anchor_geometry
from fgloc.estimator.policy import Host


class Absolute:
    """Anchor, fix and altitude records, into the graph builder."""

    def __init__(self, host: Host) -> None:
        self.host = host
        self.fix_check = FixCheck(host.config.fix)
        self.bias_walk = BiasWalk(host.config.fix)
        self._walk_chain: dict[str, object] = {}  # the chain each node's walk is fitted on
        self.anchor_warning: str | None = None  # of the anchors' geometry

    def anchor(self, rec: Anchor) -> None:
        """A surveyed anchor. The first definition of an ID wins: a later one elsewhere is
        counted and warned about; a node tracked until its anchor record arrives becomes it."""
        world_p = np.asarray(rec.xyz, float)
        if rec.id in self.host.builder.anchors:
            self._anchor_again(rec.id, world_p, rec.sigma)
            return
        if rec.id in self.host.builder.chains or rec.id in self.host.pending:
            self.host.builder.drop_chain(rec.id)
            self.host.pending.pop(rec.id, None)
            self.host.counts["nodes that became anchors mid-log"] += 1
            self.host.warn(f"'{rec.id}' was tracked as a node until its anchor record arrived")
        self.host.builder.add_anchor(rec.id, world_p, rec.sigma)
        self.host.status[rec.id] = NodeStatus(rec.id, "anchor")
        geometry = anchor_geometry(
            self.host.builder.anchor_positions(), self.host.config.range.sigma_m
        )
        self.anchor_warning = geometry.warning()

    def _anchor_again(self, node_id: str, world_p: np.ndarray, sigma: float | None) -> None:
        moved = float(np.linalg.norm(world_p - self.host.builder.anchors[node_id][1]))
        tolerance = 3.0 * max(sigma or 0.0, self.host.config.anchor.exact_sigma_m)
        if moved <= tolerance:
            self.host.counts["anchor records repeated"] += 1
            return
        self.host.counts["anchor records conflicting (first definition kept)"] += 1
        self.host.warn(
            f"anchor '{node_id}' redefined {moved:.2f} m from its first position; "
            "the first definition is kept"
        )

    def _not_for_anchor(self, node_id: str, kind: str) -> bool:
        """Anchors are surveyed: a fix or height of one is counted and not used."""
        if node_id not in self.host.builder.anchors:
            return False
        self.host.counts[f"unused: {kind} of an anchor"] += 1
        return True

    def fix(self, rec: Fix) -> None:
        if self._not_for_anchor(rec.id, "fix"):
            return
        self.host.touch(rec.id, rec.t)
        self.host.fixed_nodes.add(rec.id)
        for plugin in self.host.plugins:
            plugin.heard_fix(rec)
        sigma = np.broadcast_to(np.asarray(rec.sigma, float), (3,))
        z = np.asarray(rec.xyz, float)
        if rec.id in self.host.builder.chains:
            innovation = z - self.host.builder.predict(rec.id, rec.t)
            if self._jumped(rec, innovation):
                return
            self._fit_walk(rec.id, rec.t, innovation)
            self.host.count_added(self.host.builder.add_fix(rec.t, rec.id, z, sigma), "fix")
            self.host.last_measured[rec.id] = rec.t
            return
        cov = np.diag(sigma**2)
        vel_sigma = self.host.config.init.vel_sigma_mps
        self.host.builder.start_chain(
            rec.id, rec.t, z, np.zeros(3), cov, vel_sigma, self.host.motion_of(rec.id)
        )
        self.host.now_tracking(rec.id, rec.t, "entered from its absolute fix")
        self.host.counts["used: fix"] += 1

    def _fit_walk(self, node_id: str, t: float, innovation: np.ndarray) -> None:
        """The node's fix bias walk fitted to its innovations so far (`biaswalk`), for the
        bias states from here on, and reported; afresh when the node's chain is a new one
        (however it started again: its old chain's innovations would read as a step)."""
        cfg = self.host.config.fix
        if not (cfg.bias and cfg.bias_walk_estimate and cfg.bias_tau_s <= 0.0):
            return
        chain = self.host.builder.chains[node_id]
        if self._walk_chain.get(node_id) is not chain:
            self.bias_walk.forget(node_id)
            self._walk_chain[node_id] = chain
        self.bias_walk.observe(node_id, t, innovation)
        rate = self.bias_walk.rate(node_id, t)
        self.host.builder.fix_biases.walk_m_sqrt_s[node_id] = rate
        self.host.status[node_id].calibration["fix_bias_walk_m_sqrt_s"] = round(rate, 4)

    def _jumped(self, rec: Fix, innovation: np.ndarray) -> bool:
        """A fix far off its node's estimate (`fixcheck`): set aside, counted, reported."""
        if not self.host.config.fix.jump_check:
            return False
        jump = self.fix_check.judge(rec.id, rec.t, innovation)
        if jump is None:
            return False
        self.host.counts["fixes set aside: a jump off the node's estimate"] += 1
        self.host.status[rec.id].checks["fix_jump"] = _jump_report(
            jump, self.fix_check.jumps(rec.id)
        )
        return True

    def altitude(self, rec: Altitude) -> None:
        if self._not_for_anchor(rec.id, "altitude"):
            return
        self.host.touch(rec.id, rec.t)
        self.host.altitude_nodes.add(rec.id)
        sigma = rec.sigma or self.host.config.altitude.sigma_m
        if rec.id in self.host.builder.chains:
            self.host.count_added(
                self.host.builder.add_altitude(rec.t, rec.id, rec.z, sigma), "altitude"
            )
            return
        self.host.pending[rec.id].altitudes.append((rec.t, rec.z, rec.sigma))
        self.host.counts["buffered: altitude"] += 1


def _jump_report(jump: Jump, count: int) -> dict[str, object]:
    return {
        "t": round(jump.t, 3),
        "since_t": round(jump.since_t, 3),
        "count": count,
        "offset_m": round(jump.offset_m, 2),
        "reason": (
            f"fix {jump.offset_m:.1f} m ({jump.scales:.0f}x its recent spread) off the node's "
            f"estimate since t={jump.since_t:.1f}: a GPS jump; its fixes are set aside"
        ),
    }
