"""One frame over time for a network without anchors (Locate3D, fgloc issue 27).

Peer measurements say nothing of where a network without anchors stands as a whole: each
epoch's solve fixes its gauge on one node (`network._gauge`), and when that node walks, or
the node chosen changes, the whole frame moves with it from epoch to epoch, though each
epoch's shape is right. `FrameHold` keeps the frame of the first epoch: every later epoch's
solution is moved, rigidly, onto where its nodes were, and because the measurements carry no
information about the gauge that move changes no residual.

Each node has a reference position in the held frame, filtered over the epochs with two
hypotheses weighed by its innovations: standing still (no step: its reference the average of
every epoch since it stopped) or moving (a step whose variance is estimated from the node's
own innovations while it moves). An epoch's move is the rigid fit (rotation about z and a
shift where every node of the frame has its tilt from an IMU, else a full rotation) weighted
by each node's predicted uncertainty and made robust (Tukey's biweight, at a scale the
residuals may widen) to a node that has just begun to walk. The frame is then held by the
nodes that stand still, to the precision of their averages; a frame held by references of
short memory would random-walk with each epoch's noise. The estimates' own variance is
fitted from the lower quartile of the nodes' epoch-to-epoch moves, not taken from their
covariances, which in a local frame are relative to the node the gauge holds. A local frame
where no node has a reference yet (the first epoch, or a component new since) is its own,
and its nodes' references start there; one with too few to turn it by (two, or on a line)
is shifted only. A network whose nodes all move has nothing to hold its frame by: the
consensus then follows whichever nodes agree, and the frame drifts.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Collection
from dataclasses import dataclass, replace
from itertools import combinations

import gtsam
import numpy as np

from fgloc.core.records import Estimate, mat3
from fgloc.eval.align import can_fit, fit_rigid, fit_yaw, transform_estimate

MOTION_PRIOR_M = 0.1  # a moving node's step per epoch and axis (1 sigma) before it is fitted
MOTION_MEMORY = 0.2  # the weight of a moving node's latest step in its fitted variance
START_MOVING = 0.05  # prior odds a still node is moving by the next epoch
KEEP_MOVING = 0.8  # and that a moving one still is
DEFAULT_SIGMA_M = 0.1  # an estimate's position sigma per axis, before it is fitted
OWN_FLOOR_M = 0.01  # the fitted sigma's floor
OWN_MEMORY = 0.3  # the weight of an epoch's fit of it
CHI2_3_QUARTILE_PER_AXIS = 0.404  # the lower quartile of a chi-square with 3 degrees, over 3
TUKEY_C = 4.0  # normalised residual (a 3-D distance over its sigma) given no weight
CHI3_MEDIAN = 1.54  # the median of a 3-D distance over its sigma (chi, 3 degrees)
FIT_ITERATIONS = 5
FORGET_EPOCHS = 30  # a node not estimated for this many epochs loses its reference
CONSENSUS_TRIPLES = 200  # at most, to start the robust fit from


Fit = tuple[np.ndarray, np.ndarray]  # R, t: held = R p + t


@dataclass
class _Reference:
    xyz: np.ndarray  # in the held frame
    var: float  # the reference's own variance, per axis
    moving: float  # the probability the node is moving
    step: float  # its step variance per epoch and axis when it moves (fitted)
    last: np.ndarray  # its latest estimate, in the held frame

    def predicted_step(self) -> float:
        """The step variance expected by the next epoch."""
        return _prior_moving(self.moving) * self.step

    def predicted(self, own: float) -> float:
        """The next innovation's variance: the reference's, the step's, the estimate's."""
        return self.var + self.predicted_step() + own


def _prior_moving(p: float) -> float:
    return KEEP_MOVING * p + START_MOVING * (1.0 - p)


class FrameHold:
    """Holds every local frame of an epoch-by-epoch solve where its first epoch put it."""

    def __init__(self) -> None:
        self._refs: dict[str, _Reference] = {}
        self._own = DEFAULT_SIGMA_M**2  # an estimate's position variance per axis (fitted)
        self._epoch = 0
        self._seen: dict[str, int] = {}  # node -> the epoch it was last estimated in

    def hold(
        self,
        estimates: list[Estimate],
        poses: dict[str, gtsam.Pose3],
        levelled: Collection[str],
        counts: Counter[str],
    ) -> tuple[list[Estimate], dict[str, gtsam.Pose3]]:
        """The epoch's estimates and poses moved into the held frames (a world frame is
        left alone); `levelled`: the nodes whose tilt an IMU gives."""
        frames: dict[str, list[int]] = {}
        for i, e in enumerate(estimates):
            frame = e.extra.get("frame")
            if isinstance(frame, str) and frame != "world":
                frames.setdefault(frame, []).append(i)
            else:
                self._refs.pop(e.id, None)
        self._epoch += 1
        for e in estimates:
            self._seen[e.id] = self._epoch
        for node in [n for n, k in self._seen.items() if self._epoch - k > FORGET_EPOCHS]:
            self._refs.pop(node, None)  # gone for long: where it was holds nothing now
            del self._seen[node]
        out, moved = list(estimates), dict(poses)
        for frame in sorted(frames):
            rows = frames[frame]
            ests = [estimates[i] for i in rows]
            fit = self._fit(ests, all(e.id in levelled for e in ests))
            if fit is None:
                counts["local frames begun (no node of theirs seen before)"] += 1
            else:
                R, t, how = fit
                counts[how] += 1
                move = gtsam.Pose3(gtsam.Rot3(R), t)
                for i in rows:
                    out[i] = _widened(transform_estimate(estimates[i], R, t), self._own)
                    if out[i].id in moved:
                        moved[out[i].id] = move.compose(moved[out[i].id])
            self._update([out[i] for i in rows])
        return out, moved

    def _fit(
        self, ests: list[Estimate], yaw_only: bool
    ) -> tuple[np.ndarray, np.ndarray, str] | None:
        """The weighted, robust rigid move of a frame's estimates onto their references."""
        seen = [e for e in ests if e.id in self._refs]
        if not seen:
            return None
        est_p = np.array([e.xyz for e in seen], float)
        ref_p = np.array([self._refs[e.id].xyz for e in seen])
        var = np.array([self._refs[e.id].predicted(self._own) for e in seen])
        if not can_fit(est_p, ref_p, yaw_only):
            # too few seen before to turn the frame by (two nodes, or on a line): a shift
            shift = (ref_p - est_p).T @ (1.0 / var) / float(np.sum(1.0 / var))
            return np.eye(3), shift, "local frames held by a shift only (too few nodes to turn)"
        fit = fit_yaw if yaw_only else fit_rigid
        weights = 1.0 / var
        still = np.array([1.0 - _prior_moving(self._refs[e.id].moving) for e in seen])
        R, t = _consensus(est_p, ref_p, var, still, fit)
        for _ in range(FIT_ITERATIONS):
            tukey = _tukey(np.linalg.norm(est_p @ R.T + t - ref_p, axis=1) / np.sqrt(var))
            if np.count_nonzero(tukey) < 3:  # too few left to fit on: keep the last fit
                break
            R, t = fit(est_p, ref_p, weights=weights * tukey)
        return R, t, "local frames held over epochs"

    def _update(self, ests: list[Estimate]) -> None:
        """Every node's reference filtered with its estimate in the held frame, then the
        estimates' own variance fitted from how far nodes went since the last epoch: the
        lower quartile over the nodes (a still node goes twice its own variance; a moving
        one more, so the quartile holds while a quarter of the nodes stand still), one for
        all (from its innovations alone a node's own would be confused with its step)."""
        went: list[float] = []
        for e in ests:
            xyz = np.asarray(e.xyz, float)
            ref = self._refs.get(e.id)
            if ref is None:
                self._refs[e.id] = _Reference(xyz, self._own, START_MOVING, MOTION_PRIOR_M**2, xyz)
                continue
            self._refs[e.id] = _filtered(ref, xyz, self._own)
            went.append(float(np.sum((xyz - ref.last) ** 2)) / 3.0)
        if len(went) >= 3:
            fitted = float(np.quantile(went, 0.25)) / (2.0 * CHI2_3_QUARTILE_PER_AXIS)
            self._own = (1.0 - OWN_MEMORY) * self._own + OWN_MEMORY * max(fitted, OWN_FLOOR_M**2)


def _widened(e: Estimate, own: float) -> Estimate:
    """The estimate's covariance in the held frame: its own (relative to the node the gauge
    held) and the frame's fitted variance, which the move onto the references carries (the
    gauge's node otherwise says it is known to a millimetre)."""
    if e.cov is None:
        return e
    return replace(e, cov=mat3(np.asarray(e.cov, float) + own * np.eye(3)))


def _tukey(d: np.ndarray) -> np.ndarray:
    """Tukey's biweight of normalised residuals, at a scale they widen where the variances
    are too small."""
    scale = max(1.0, float(np.median(d)) / CHI3_MEDIAN)
    u = d / (TUKEY_C * scale)
    return np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)


def _consensus(
    est_p: np.ndarray,
    ref_p: np.ndarray,
    var: np.ndarray,
    still: np.ndarray,
    fit: Callable[..., Fit],
) -> Fit:
    """The start of the robust fit: of the least-squares fit and the fits on triples of
    nodes (every triple of a small frame, `CONSENSUS_TRIPLES` drawn in a large one), the one
    that most nodes agree with (the least Tukey loss, each node's as much as it is expected
    to stand still: a moving node's wide variance would make it agree with any fit). Where
    most nodes have just begun to move, a least-squares start would follow them."""
    n = len(est_p)
    candidates = [fit(est_p, ref_p, weights=1.0 / var)]
    if n > 3:
        if n * (n - 1) * (n - 2) // 6 <= CONSENSUS_TRIPLES:
            triples = np.array(list(combinations(range(n), 3)))
        else:
            rng = np.random.default_rng(0)
            triples = np.array([rng.choice(n, 3, replace=False) for _ in range(CONSENSUS_TRIPLES)])
        for rows in triples:
            if can_fit(est_p[rows], ref_p[rows], False):
                candidates.append(fit(est_p[rows], ref_p[rows]))

    def loss(candidate: Fit) -> float:
        R, t = candidate
        u = np.linalg.norm(est_p @ R.T + t - ref_p, axis=1) / np.sqrt(var) / TUKEY_C
        return float(still @ np.where(u < 1.0, 1.0 - (1.0 - u**2) ** 3, 1.0))

    return min(candidates, key=loss)


def _filtered(ref: _Reference, xyz: np.ndarray, own: float) -> _Reference:
    """One epoch of a node's reference: the still and the moving update, each weighed by
    how well it predicted the innovation, merged (first and second moments); the step's
    variance fitted from what the innovation leaves, as much as the node is moving."""
    innovation = xyz - ref.xyz
    square = float(innovation @ innovation)
    prior = _prior_moving(ref.moving)
    gains, log_like = [], []
    for step in (0.0, ref.step):
        predicted = ref.var + step
        total = predicted + own
        gains.append((predicted / total, (1.0 - predicted / total) * predicted))
        log_like.append(-1.5 * np.log(total) - 0.5 * square / total)
    odds = np.exp(np.clip(log_like[1] - log_like[0], -50.0, 50.0)) * prior / (1.0 - prior)
    moving = float(odds / (1.0 + odds))
    (k_still, v_still), (k_move, v_move) = gains
    gain = (1.0 - moving) * k_still + moving * k_move
    spread = (1.0 - moving) * moving * (k_move - k_still) ** 2 * square / 3.0
    var = (1.0 - moving) * v_still + moving * v_move + spread
    stepped = square / 3.0 - ref.var - own  # what a step explains
    step = ref.step + MOTION_MEMORY * moving * (max(stepped, MOTION_PRIOR_M**2) - ref.step)
    return _Reference(ref.xyz + gain * innovation, var, moving, step, xyz)
