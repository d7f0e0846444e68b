"""The two solvers behind the shared graph: a fixed-lag iSAM2 smoother (online, bounded
memory) and a whole-history iSAM2 (offline). Both take a GraphDelta per update."""

from __future__ import annotations

from typing import Any, SupportsFloat, SupportsIndex, SupportsInt

import gtsam
import numpy as np

from fgloc.core.keys import ANCHOR_CHAR, BIAS_CHAR, EXTERNAL_CHAR, POSITION_CHAR, VELOCITY_CHAR
from fgloc.core.timebase import TIME_EPS_S, grid_index
from fgloc.estimator.delta import GraphDelta

NEVER = 1e9
WILDFIRE_M = 0.01
Stamps = dict[SupportsInt | SupportsIndex, SupportsFloat | SupportsIndex]


def _thresholds(position_m: float) -> gtsam.ISAM2ThresholdMap:
    """Relinearise positions past `position_m` and velocities past twice that (per second);
    anchors and fix biases enter linearly (or nearly) and are never relinearised, so that
    one of them moving does not drag every factor it touches into a relinearisation."""
    thresholds = gtsam.ISAM2ThresholdMap()
    for char, value in (
        (POSITION_CHAR, position_m),
        (EXTERNAL_CHAR, position_m),
        (VELOCITY_CHAR, 2.0 * position_m),
        (ANCHOR_CHAR, NEVER),
        (BIAS_CHAR, NEVER),
    ):
        thresholds.insert((char, np.full(3, value)))
    return thresholds


# a key character's relinearisation thresholds, one per dimension of its variables
Thresholds = dict[str, np.ndarray]


def _isam_params(
    relinearize_threshold: float,
    relinearize_skip: int,
    factorization: str = "CHOLESKY",
    thresholds: Thresholds | None = None,
) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    if thresholds is None:
        params.setRelinearizeThreshold(_thresholds(relinearize_threshold))
    else:
        given = gtsam.ISAM2ThresholdMap()
        for char, values in thresholds.items():
            given.insert((char, np.asarray(values, dtype=float)))
        params.setRelinearizeThreshold(given)
    params.relinearizeSkip = relinearize_skip
    params.findUnusedFactorSlots = True
    # check relinearisation only down the part of the tree the new data touched
    params.enablePartialRelinearizationCheck = True
    # back-substitute only where the solution moves by more than a centimetre
    gauss_newton = gtsam.ISAM2GaussNewtonParams()
    gauss_newton.setWildfireThreshold(WILDFIRE_M)
    params.setOptimizationParams(gauss_newton)
    params.setFactorization(factorization)
    return params


def _newest(stamps: Stamps) -> float:
    return max((float(v) for v in stamps.values()), default=-np.inf)


def _estimate(solver: Any, keys: list[int] | None = None) -> gtsam.Values:
    """An iSAM2's (or fixed-lag smoother's) estimate; where back-substitution meets an
    indeterminate system that the update let through (a node ranged once, to a node that is
    not an anchor, beside a single fix), the linearisation point: the last values that solved,
    never a crash."""
    try:
        return solver.calculateEstimate(keys) if keys is not None else solver.calculateEstimate()
    except RuntimeError:
        isam = solver.getISAM2() if hasattr(solver, "getISAM2") else solver
        theta = isam.getLinearizationPoint()
        if keys is None:
            return gtsam.Values(theta)
        out = gtsam.Values()
        for k in keys:
            out.insert(k, theta.atPoint3(k))
        return out


def _recovered(
    stored: gtsam.NonlinearFactorGraph,
    factors_before: int,
    estimate: gtsam.Values,
    delta: GraphDelta,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """What a failed update leaves to rebuild from: the stored factors (the failed update's
    own among them if it got as far as storing them) and the estimate plus the new values.

    `factors_before` counts the non-empty factors before the update: iSAM2 reuses freed
    slots, so the graph's size alone does not tell whether the new factors were stored."""
    factors = gtsam.NonlinearFactorGraph()
    replaced = set(delta.removals)  # a re-weighed factor's old version stays out
    for i in range(stored.size()):
        if stored.exists(i) and i not in replaced:
            factors.add(stored.at(i))
    if stored.nrFactors() == factors_before:
        factors.push_back(delta.factors)
    return factors, merged_values(estimate, delta.values)


def merged_values(estimate: gtsam.Values, new: gtsam.Values) -> gtsam.Values:
    """The estimate plus the new values not in it yet."""
    out = gtsam.Values(estimate)
    for key in new.keys():  # noqa: SIM118 (gtsam.Values is not a mapping)
        if not out.exists(key):
            out.insert(key, new.atPoint3(key))
    return out


class FixedLagBackend:
    """iSAM2 over a sliding window: keys stamped older than `lag_s` are marginalised.

    Marginalising makes iSAM2 re-eliminate the whole window, so it is done in batches:
    stamps are rounded down to `every_s`, and old keys leave together once per `every_s`.
    The grid of that rounding starts at the first stamp, not at t = 0, and iSAM2 is given
    each stamp as its cell's number times `every_s` (a time since that origin, which no
    shift of the log's clock rounds differently), so a log shifted by a constant time is
    marginalised at the same points of its data.
    """

    def __init__(
        self,
        lag_s: float,
        every_s: float,
        relinearize_threshold: float,
        relinearize_skip: int,
        thresholds: Thresholds | None = None,
    ) -> None:
        """`thresholds`: per key character, for a graph of other keys than fgloc's points
        (`fgloc.core.keys`), such as a rigid body's poses and biases."""
        self.lag_s = lag_s
        self.every_s = every_s
        self._settings = (relinearize_threshold, relinearize_skip)
        self._thresholds = thresholds
        self.smoother = self._new_smoother("CHOLESKY")
        self.recoveries = 0
        self.failed_marginals = 0  # marginals of an indeterminate system, not reported
        self.origin_s: float | None = None  # the first stamp: the rounding grid's zero
        self.grid_offset_s = 0.0  # the grid's zero this far after the first stamp
        self._qr_until: float | None = None  # on QR after a failure, until this stamp
        self.factorization = "CHOLESKY"
        self.rebuilds = 0  # new smoothers for any reason (factor indices start afresh)
        self.tree_rebuilt = False  # the last update marginalised or re-ordered the whole tree
        # keys of the last update's new factors: iSAM2 orders them last, at the top of the
        # tree, where a marginal is cheap (a key deep in the tree costs tens of ms)
        self.near_root: set[int] = set()

    def _grid_floor(self, t: float) -> float:
        """`t` rounded down to the marginalisation grid, as a time since the grid's origin
        (the stamp iSAM2 is given)."""
        if self.origin_s is None:
            self.origin_s = t + self.grid_offset_s
        return grid_index(t, self.origin_s, self.every_s) * self.every_s

    def _new_smoother(self, factorization: str) -> gtsam.IncrementalFixedLagSmoother:
        return gtsam.IncrementalFixedLagSmoother(
            self.lag_s, _isam_params(*self._settings, factorization, self._thresholds)
        )

    def update(self, delta: GraphDelta) -> None:
        """Add one round. Cholesky is fast; when it meets a numerically indeterminate system
        (a barely observed node beside stiff motion priors) the window is rebuilt once with
        QR, which works on the square-root information. Once the window that failed has
        left (two lags later) the window is rebuilt with Cholesky again: QR is slower, and
        glibc keeps the heap its updates churn (a 2 h run grew 1.5x on QR)."""
        if self.origin_s is None and delta.stamps:
            self.origin_s = min(delta.stamps.values()) + self.grid_offset_s
        stamps: Stamps = {k: self._grid_floor(v) for k, v in delta.stamps.items()}
        self.tree_rebuilt, self.near_root = False, set()
        graph = self.smoother.getFactors()
        before = graph.nrFactors()
        keys_before = self.smoother.getISAM2().getLinearizationPoint().size()
        removals = [i for i in delta.removals if i >= 0 and graph.exists(i)]
        try:
            self.smoother.update(delta.factors, delta.values, stamps, removals)
        except RuntimeError:
            self._rebuild(delta, stamps, before)
            self._qr_until = _newest(stamps) + 2.0 * self.lag_s
            self.tree_rebuilt = True
            return
        result = self.smoother.getISAM2Result()
        keys_after = self.smoother.getISAM2().getLinearizationPoint().size()
        marginalised = keys_after < keys_before + delta.values.size()
        self.tree_rebuilt = marginalised or bool(result.getBatchReorderTriggered())
        self.near_root = set(result.getObservedKeys())
        indices = list(result.getNewFactorsIndices())
        for item in delta.reweighable:
            item.index = int(indices[item.slot]) if item.slot < len(indices) else -1
        for kf in delta.motion:
            kf.motion_index = int(indices[kf.motion_slot]) if kf.motion_slot < len(indices) else -1
        if self._qr_until is not None and _newest(stamps) >= self._qr_until:
            self._back_to_cholesky()
            if self.factorization == "CHOLESKY":  # renumbered: these indices are the old
                for item in delta.reweighable:
                    item.index = -1
                for kf in delta.motion:
                    kf.motion_index = -1
                self.tree_rebuilt = True

    def _back_to_cholesky(self) -> None:
        """The window rebuilt with Cholesky; if that fails too, QR stays for two more lags."""
        old = self.smoother
        stored = old.getFactors()
        factors, theta = _recovered(stored, stored.nrFactors(), _estimate(old), GraphDelta())
        stamps: Stamps = {k: float(v) for k, v in old.timestamps().items()}
        fresh = self._new_smoother("CHOLESKY")
        try:
            fresh.update(factors, theta, stamps)
        except RuntimeError:
            self._qr_until = _newest(stamps) + 2.0 * self.lag_s
            return
        self.smoother = fresh
        self.factorization = "CHOLESKY"
        self._qr_until = None
        self.rebuilds += 1  # every factor index is new

    def idle(self) -> None:
        """A round with nothing to add: the tree stays as it is."""
        self.tree_rebuilt, self.near_root = False, set()

    def estimate(self) -> gtsam.Values:
        """The current estimate of every state in the window."""
        return _estimate(self.smoother)

    def holds(self, index: int) -> bool:
        """The solver's graph still has the factor at `index` (not marginalised out)."""
        graph = self.smoother.getFactors()
        return 0 <= index < graph.size() and graph.exists(index)

    def holds_on(self, index: int, keys: tuple[int, ...]) -> bool:
        """The solver's graph has, at `index`, a factor on exactly these keys (a slot that
        marginalisation emptied may have been given to another factor since)."""
        if not self.holds(index):
            return False
        return tuple(self.smoother.getFactors().at(index).keys()) == keys

    def _rebuild(self, delta: GraphDelta, stamps: Stamps, factors_before: int) -> None:
        """A new smoother over the window (the failed update may have stored its factors
        and values already; neither is added twice)."""
        old = self.smoother
        factors, theta = _recovered(old.getFactors(), factors_before, _estimate(old), delta)
        all_stamps: Stamps = {k: float(v) for k, v in old.timestamps().items()}
        all_stamps.update(stamps)
        self.smoother = self._new_smoother("QR")
        self.factorization = "QR"
        self.smoother.update(factors, theta, all_stamps)
        self.recoveries += 1
        self.rebuilds += 1

    def cutoff(self, now: float) -> float:
        """Keyframes older than this may have been marginalised: the smoother drops keys whose
        rounded stamp is older than its newest stamp minus the lag."""
        oldest_kept = self._grid_floor(now) - self.lag_s  # since the origin, as iSAM2 does
        k = float(np.ceil(oldest_kept / self.every_s))
        k -= 1.0 if (k - 1.0) * self.every_s >= oldest_kept else 0.0  # iSAM2's own test
        k += 1.0 if k * self.every_s < oldest_kept else 0.0
        assert self.origin_s is not None
        # a keyframe on the cell's edge (up to clock rounding) is in the cell: it is kept
        return self.origin_s + k * self.every_s - TIME_EPS_S

    def points(self, keys: list[int]) -> dict[int, np.ndarray]:
        if not keys:
            return {}
        values = _estimate(self.smoother, keys)
        return {k: values.atPoint3(k) for k in keys}

    def covariances(self, keys: list[int]) -> dict[int, np.ndarray]:
        """Marginal covariances of several keys, one at a time from iSAM2's Bayes tree (a
        joint marginal over keys far apart in the tree costs far more than the single ones)."""
        isam = self.smoother.getISAM2()
        out = {}
        for k in keys:
            try:
                out[k] = np.asarray(isam.marginalCovariance(k))
            except RuntimeError:  # an indeterminate system (e.g. a motion model far too tight)
                self.failed_marginals += 1  # the node keeps its last marginal, grown
        return out

    def joint_covariances(self, keys: list[int]) -> dict[int, np.ndarray]:
        """The same marginals (of Point3 keys), all at once, by eliminating all else from the window
        linearised where iSAM2 holds it (so equal to `covariances`). After most of the tree
        was re-eliminated (marginalisation) iSAM2's first marginal rebuilds its shortcuts to
        the root: 15-35 ms for one key on the nine-node testbed, where this takes 6-12 ms
        for every node."""
        if not keys:
            return {}
        isam = self.smoother.getISAM2()
        linear = isam.getFactorsUnsafe().linearize(isam.getLinearizationPoint())
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        try:
            information, _ = linear.marginal(keys).hessian(ordering)
            joint = np.linalg.inv(information)
        except (RuntimeError, np.linalg.LinAlgError):  # (Cholesky) indeterminate: iSAM2's own
            return self.covariances(keys)
        dim = joint.shape[0] // len(keys)  # Point3 keys: 3 each
        return {
            k: joint[dim * i : dim * (i + 1), dim * i : dim * (i + 1)] for i, k in enumerate(keys)
        }


class FullBackend:
    """iSAM2 over the whole history: the offline smoother's solver (Cholesky, rebuilt once
    with QR if it meets an indeterminate system, as the fixed-lag one)."""

    def __init__(self, relinearize_threshold: float, relinearize_skip: int) -> None:
        self._settings = (relinearize_threshold, relinearize_skip)
        self.isam = gtsam.ISAM2(_isam_params(*self._settings, "CHOLESKY"))
        self.recoveries = 0

    def update(self, delta: GraphDelta) -> None:
        before = self.isam.getFactorsUnsafe().nrFactors()
        try:
            self.isam.update(delta.factors, delta.values)
        except RuntimeError:
            self._rebuild(delta, before)

    def _rebuild(self, delta: GraphDelta, factors_before: int) -> None:
        old = self.isam
        factors, theta = _recovered(old.getFactorsUnsafe(), factors_before, _estimate(old), delta)
        self.isam = gtsam.ISAM2(_isam_params(*self._settings, "QR"))
        self.isam.update(factors, theta)
        self.recoveries += 1

    def settle(self, iterations: int) -> None:
        """Relinearise-and-solve passes with no new data, relinearisation forced."""
        for _ in range(iterations):
            self.isam.update(
                gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True
            )

    def points(self, keys: list[int]) -> dict[int, np.ndarray]:
        if not keys:
            return {}
        values = _estimate(self.isam, sorted(set(keys)))
        return {k: values.atPoint3(k) for k in keys}

    def all_values(self) -> gtsam.Values:
        return self.isam.calculateBestEstimate()

    def covariance(self, key: int) -> np.ndarray:
        return np.asarray(self.isam.marginalCovariance(key))

    def has(self, key: int) -> bool:
        return bool(self.isam.getLinearizationPoint().exists(key))


class WindowedHistory:
    """The offline smoother's causal pass in bounded time per record: a fixed-lag iSAM2
    (`FixedLagBackend`) over the last `lag_s`, and every state's value as the window last
    held it before it left (the start of the final whole-graph solve, `refine.py`). It
    updates and answers for points and values as `FullBackend` does; its marginals are the
    window's (`covariances`, of keys still in it)."""

    def __init__(
        self, lag_s: float, every_s: float, relinearize_threshold: float, relinearize_skip: int
    ) -> None:
        self.window = FixedLagBackend(lag_s, every_s, relinearize_threshold, relinearize_skip)
        self.history = gtsam.Values()  # states that left the window (and older guesses)
        self._kept_until = -np.inf  # the cutoff the history was last taken at

    def cutoff(self, now: float) -> float:
        """Keyframes older than this may have left the window."""
        return self.window.cutoff(now) if self.window.origin_s is not None else -np.inf

    def update(self, delta: GraphDelta) -> None:
        """Add one round; the window's estimate is kept first whenever this update may
        marginalise (its cutoff moved), so no state leaves without its value."""
        newest = max(delta.stamps.values(), default=None)
        if newest is not None and self.window.origin_s is not None:
            cutoff = self.window.cutoff(newest)
            if cutoff > self._kept_until:
                self.history.insert_or_assign(self.window.estimate())
                self._kept_until = cutoff
        self.window.update(delta)

    def settle(self, iterations: int) -> None:
        """Nothing to do: the final solve relinearises the whole graph."""

    def points(self, keys: list[int]) -> dict[int, np.ndarray]:
        return self.window.points(keys)

    def all_values(self) -> gtsam.Values:
        """Every state: the window's estimate where it has one, else the value it left with."""
        out = gtsam.Values(self.history)
        out.insert_or_assign(self.window.estimate())
        return out

    def covariances(self, keys: list[int]) -> dict[int, np.ndarray]:
        """The window's marginals of `keys` (Point3 keys in it), from one joint marginal (one
        key's alone costs about as much as all of them); a key it cannot give is left out."""
        return self.window.joint_covariances(keys)
