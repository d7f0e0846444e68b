"""A walking tag's turns from its TDoAs (PnPLoc; fgloc issue 24): where a round's TDoAs
alone put the tag somewhere its prediction does not allow, it has changed its motion.

A person walking into a room and out again reverses in a fraction of a second; a
constant-velocity model of a walker's motion noise (`motion.q_move_xy`) follows that over
seconds, metres behind. The tag filter (`tag.TagFilter`) tests the horizontal shift a batch
of TDoAs asks for (their innovations against the gradients, weighed by their own variances:
`shift_fails`, p = `TURN_P`) and raises the motion noise to `motion.q_turn_xy`. The graph
(`TdoaTurns`, `plugin.PnplocPlugin`) tests a walking tag's round of TDoAs by the shift of a
robust fit of its anchors' arrivals (`arrivals.robust_shift`: an NLOS excess beginning
behind a wall is one anchor's, weighed down, not a shift of the tag), chi-square with 2
degrees (p = `GRAPH_TURN_P`) against the prediction's and the fit's covariance; a turn
raises the tag's motion noise for `motion.turn_hold_s` to what the shift says of how hard it
turned (`turn_q`: the acceleration under which the shift is a one-sigma event over the round
and the one before, where the turn began: one that began early in a round is found in the
next; never below `motion.q_turn_xy`) and loosens its motion priors over those two rounds.
A still tag is not tested: its shift is more often its NLOS changing than a start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from fgloc.systems.pnploc.arrivals import robust_shift

TURN_P = 0.01  # a batch this unlikely under the prediction: the tag is turning
TURN_CHI2 = float(chi2.ppf(1.0 - TURN_P, 2))
# the graph's, a round of a walking tag's (4-6 a second); measured on the families (1e-3 lost
# most of the walking tag's gain on the office's Gaussian seed 1: p90 0.30 -> 0.79 m)
GRAPH_TURN_P = 0.01
GRAPH_TURN_CHI2 = float(chi2.ppf(1.0 - GRAPH_TURN_P, 2))


def shift_fails(
    gx: np.ndarray, gy: np.ndarray, innovation: np.ndarray, var: np.ndarray, P: np.ndarray
) -> bool:
    """Whether the horizontal shift the TDoAs (gradients `gx`, `gy`, innovations, their own
    variances) ask for fails the chi-square test against `P` (the prediction's 2 x 2
    horizontal covariance) and the shift's own covariance."""
    found = horizontal_shift(gx, gy, innovation, var, P)
    return found is not None and found[1] > TURN_CHI2


def horizontal_shift(
    gx: np.ndarray, gy: np.ndarray, innovation: np.ndarray, var: np.ndarray, P: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """The horizontal shift the TDoAs ask for and its Mahalanobis distance (squared) under
    `P` and the shift's own covariance; None where they do not fix the position."""
    w = 1.0 / var
    a, b, c = float(w @ (gx * gx)), float(w @ (gx * gy)), float(w @ (gy * gy))
    det = a * c - b * b
    if det <= 1e-12 * max(a + c, 1e-300) ** 2:
        return None  # the batch does not fix the horizontal position
    ux, uy = float(w @ (gx * innovation)), float(w @ (gy * innovation))
    sx, sy = (c * ux - b * uy) / det, (a * uy - b * ux) / det  # the shift, (info)^-1 u
    # s = P_xy + info^-1, 2 x 2, and the shift's Mahalanobis distance under it
    s11, s12, s22 = P[0, 0] + c / det, P[0, 1] - b / det, P[1, 1] + a / det
    det_s = s11 * s22 - s12 * s12
    return np.array([sx, sy]), (s22 * sx * sx - 2.0 * s12 * sx * sy + s11 * sy * sy) / det_s


def turn_q(shift_m: np.ndarray, span_s: float) -> float:
    """The white-noise acceleration (m^2/s^3 per axis) under which a shift this large over
    `span_s` is a one-sigma event (position variance q span^3 / 3): how hard the tag turned."""
    return 3.0 * float(shift_m @ shift_m) / 2.0 / max(span_s, 1e-3) ** 3


@dataclass
class _Batch:
    t0: float
    rows: list[tuple[str, str, float, float]] = field(default_factory=list)  # a b r sigma


class TdoaTurns:
    """The graph's turn test of each tracked tag, over batches `period_s` long of the TDoAs
    that passed the gate: the tag's shift from the robust fit of its anchors' pseudo-range
    innovations (`arrivals.robust_shift`: an arrival's error, an NLOS excess beginning
    behind a wall, is one anchor's and is weighed down, not taken for a shift of the tag),
    tested against the prediction's and the fit's covariance (p = `GRAPH_TURN_P`)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._batches: dict[str, _Batch] = {}

    def add(
        self, tag: str, t: float, a: str, b: str, innovation: float, sigma: float
    ) -> tuple[float, float] | None:
        """One TDoA of `tag` at `t` between anchors `a` and `b`; when its batch is
        `period_s` long, the span to loosen if it turns out a turn (the batch and the one
        before), else None."""
        batch = self._batches.get(tag)
        if batch is None or t < batch.t0:
            batch = self._batches[tag] = _Batch(t)
        batch.rows.append((a, b, innovation, sigma))
        # the span tested, and the batch before it: a turn early in a batch is seen in the next
        return (batch.t0 - self.period_s, t) if t - batch.t0 >= self.period_s else None

    def test(
        self,
        tag: str,
        anchors: dict[str, np.ndarray],
        world_p: np.ndarray,
        prediction_var: float,
    ) -> np.ndarray | None:
        """The shift of the tag's full batch (its prediction at `world_p`) if it fails the
        test against an isotropic horizontal prediction variance, else None; the batch is
        then cleared."""
        rows = [r for r in self._batches.pop(tag).rows if r[0] in anchors and r[1] in anchors]
        names = sorted({n for a, b, *_ in rows for n in (a, b)})
        if not rows:
            return None
        index = {n: i for i, n in enumerate(names)}
        to = np.array([anchors[n] for n in names]) - world_p
        q = -to[:, :2] / (np.linalg.norm(to, axis=1, keepdims=True) + 1e-9)
        ia = np.array([index[a] for a, *_ in rows])
        ib = np.array([index[b] for _, b, *_ in rows])
        sigma = float(np.median([r[3] for r in rows])) / np.sqrt(2.0)  # an arrival's
        found = robust_shift(ia, ib, np.array([r[2] for r in rows]), q, sigma)
        if found is None:
            return None
        shift, cov = found
        S = cov + prediction_var * np.eye(2)
        return shift if float(shift @ np.linalg.solve(S, shift)) > GRAPH_TURN_CHI2 else None

    def forget(self, tag: str) -> None:
        self._batches.pop(tag, None)
