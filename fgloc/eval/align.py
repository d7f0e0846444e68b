"""Move estimates onto the truth by the best rigid transform before scoring them.

Without anchors a network is solved in a frame of its own: its shape may be right while its
position and heading are arbitrary. Aligning each such frame onto the truth (least squares on
matched position pairs: an estimate and the truth interpolated at its time) scores the shape
alone. `rigid` fits a rotation and a translation (Kabsch/Umeyama without scale, with the
reflection guard: never a mirror image); `yaw` fits only a rotation about z and a translation,
the right transform when the tilt is known (an IMU gives every Locate3D node its roll and pitch).

Estimates are fitted per value of `extra["frame"]` (each connected component of an anchorless
network has its own `local:<k>`); estimates without the field form one frame. A `"world"`
frame is already tied to the anchors and is left as it is, unless the mode ends in `-all`.
A frame with too few matched points (3 not on one line for `rigid`, 2 apart horizontally for
`yaw`) is reported and left as it is. Covariance, velocity and orientation turn with the
positions, so NEES and heading errors are scored in the truth's frame too.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Literal

import numpy as np

from fgloc.core.records import Estimate, Truth, mat3, vec3
from fgloc.eval.metrics import TruthTrack, truth_tracks

MIN_SPREAD_M = 1e-6  # RMS spread across the line (rigid) or horizontally (yaw) to fit at all
WORLD = "world"

ALIGN_HELP = (
    "move the estimates onto the truth before scoring: none; rigid (rotation and translation, "
    "least squares, no scale, never a reflection); yaw (rotation about z and translation, for "
    "nodes whose tilt is known). One transform per extra.frame value (estimates without it "
    "form one frame); frame 'world' is left as it is unless rigid-all or yaw-all. A frame with "
    "too few points (3 not on a line; yaw: 2) is reported and scored unaligned."
)


class AlignMode(StrEnum):
    none = "none"
    rigid = "rigid"
    yaw = "yaw"
    rigid_all = "rigid-all"
    yaw_all = "yaw-all"

    @property
    def yaw_only(self) -> bool:
        return self in (AlignMode.yaw, AlignMode.yaw_all)

    def aligns(self, frame: str | None) -> bool:
        """Whether this mode moves the estimates of `frame`."""
        if self == AlignMode.none:
            return False
        return frame != WORLD or self in (AlignMode.rigid_all, AlignMode.yaw_all)


@dataclass(frozen=True)
class FrameFit:
    """One frame's fit: truth_p = R @ estimate_p + t over `points` matched pairs, with the RMS
    of the residuals after it. `status` says whether it was applied: `aligned`, `kept` (the
    mode leaves this frame alone) or `too few` (could not be fitted; left as it is)."""

    frame: str | None
    status: Literal["aligned", "kept", "too few"]
    points: int
    estimates: int
    R: np.ndarray
    t: np.ndarray
    rms_m: float = float("nan")

    @property
    def angle_deg(self) -> float:
        """The rotation's angle (degrees, 0 to 180) about `axis`."""
        return float(np.degrees(np.arccos(np.clip((np.trace(self.R) - 1) / 2, -1.0, 1.0))))

    @property
    def axis(self) -> np.ndarray:
        """The rotation's unit axis (+z where there is no rotation; either sign at 180 deg)."""
        R = self.R
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        if np.linalg.norm(w) > 1e-9:
            return w / np.linalg.norm(w)
        if self.angle_deg < 90:
            return np.array([0.0, 0.0, 1.0])
        return np.linalg.eigh((R + R.T) / 2)[1][:, -1]  # the eigenvector of eigenvalue 1


def fit_rigid(
    est_p: np.ndarray,
    truth_p: np.ndarray,
    proper: bool = True,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation R and translation t minimising sum w |R est_p + t - truth_p|^2
    (Kabsch; the sign guard turns a best reflection into the best rotation; every w 1 unless
    `weights`). Not `proper`: the best rotation or reflection (a point set known up to its
    mirror image)."""
    mu_e, mu_t, w = _centres(est_p, truth_p, weights)
    H = (est_p - mu_e).T @ (w * (truth_p - mu_t))
    U, _, Vt = np.linalg.svd(H)
    if proper:
        d = np.sign(np.linalg.det(Vt.T @ U.T))
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    else:
        R = (U @ Vt).T
    return R, mu_t - R @ mu_e


def fit_yaw(
    est_p: np.ndarray, truth_p: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The rotation about z and the translation minimising sum w |R est_p + t - truth_p|^2."""
    mu_e, mu_t, w = _centres(est_p, truth_p, weights)
    H = (est_p - mu_e)[:, :2].T @ (w * (truth_p - mu_t)[:, :2])
    yaw = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, mu_t - R @ mu_e


def _centres(
    est_p: np.ndarray, truth_p: np.ndarray, weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | float]:
    """Both sets' (weighted) centres and each point's weight, as a column (1 unweighted)."""
    if weights is None:
        return est_p.mean(axis=0), truth_p.mean(axis=0), 1.0
    w = np.asarray(weights, float) / np.sum(weights)
    return w @ est_p, w @ truth_p, w[:, None]


def can_fit(est_p: np.ndarray, truth_p: np.ndarray, yaw_only: bool) -> bool:
    """Enough geometry on both sides: a plane's worth for `rigid`, a horizontal line for `yaw`."""
    if len(est_p) < (2 if yaw_only else 3):
        return False
    for p in (est_p, truth_p):
        p = p[:, :2] if yaw_only else p
        spread = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / np.sqrt(len(p))
        if spread[0 if yaw_only else 1] <= MIN_SPREAD_M:
            return False
    return True


def align_estimates(
    estimates: Iterable[Estimate], truth: Iterable[Truth], mode: AlignMode
) -> tuple[list[Estimate], list[FrameFit]]:
    """The estimates moved frame by frame onto the truth, in their order, and one fit per frame
    (sorted by name, the unnamed frame first). Estimates of nodes without truth are moved with
    their frame but take no part in the fit."""
    ests = list(estimates)
    tracks = truth_tracks(truth)
    frames: dict[str | None, list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        frames[e.extra.get("frame")].append(i)
    fits = []
    for frame in sorted(frames, key=lambda f: (f is not None, str(f))):
        rows = frames[frame]
        fit = _fit_frame(frame, [ests[i] for i in rows], tracks, mode)
        fits.append(fit)
        if fit.status == "aligned":
            for i in rows:
                ests[i] = transform_estimate(ests[i], fit.R, fit.t)
    return ests, fits


def _fit_frame(
    frame: str | None, ests: list[Estimate], tracks: dict[str, TruthTrack], mode: AlignMode
) -> FrameFit:
    """The fit of one frame's estimates, or why there is none."""
    matched = [e for e in ests if e.id in tracks]
    est_p = np.array([e.xyz for e in matched], float).reshape(-1, 3)
    truth_p = np.array([tracks[e.id].at(np.array([e.t]))[0] for e in matched]).reshape(-1, 3)
    identity = (np.eye(3), np.zeros(3))
    if not mode.aligns(frame):
        return FrameFit(frame, "kept", len(matched), len(ests), *identity)
    if not can_fit(est_p, truth_p, mode.yaw_only):
        return FrameFit(frame, "too few", len(matched), len(ests), *identity)
    R, t = (fit_yaw if mode.yaw_only else fit_rigid)(est_p, truth_p)
    residual = est_p @ R.T + t - truth_p
    rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return FrameFit(frame, "aligned", len(matched), len(ests), R, t, rms)


def transform_estimate(e: Estimate, R: np.ndarray, t: np.ndarray) -> Estimate:
    """The estimate seen through truth_p = R p + t: position, covariance, velocity, heading."""
    return replace(
        e,
        xyz=vec3(R @ np.asarray(e.xyz, float) + t),
        cov=mat3(R @ np.asarray(e.cov, float) @ R.T) if e.cov is not None else None,
        vel=vec3(R @ np.asarray(e.vel, float)) if e.vel is not None else None,
        rpy=vec3(_rpy(R @ _rot(*e.rpy))) if e.rpy is not None else None,
        yaw=float(_rpy(R @ _rot(0.0, 0.0, e.yaw))[2]) if e.yaw is not None else None,
    )


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """world_R_body = Rz(yaw) Ry(pitch) Rx(roll), as the log format defines it."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def _rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw of a rotation matrix (the inverse of `_rot` away from pitch +-90 deg)."""
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def format_fits(fits: list[FrameFit], mode: AlignMode) -> str:
    """One line per frame (its transform, or why it was not moved), then the counts."""
    rows = [_fit_line(f, mode) for f in fits]
    counts = {s: sum(f.status == s for f in fits) for s in ("aligned", "too few", "kept")}
    rows.append(
        f"align {mode.value}: {counts['aligned']} frames aligned, {counts['too few']} with too "
        f"few points (scored unaligned), {counts['kept']} left as they are"
    )
    return "\n".join(rows)


def _fit_line(f: FrameFit, mode: AlignMode) -> str:
    name = f"frame {f.frame}" if f.frame is not None else "frame (none given)"
    if f.status == "kept":
        return f"{name}: left as it is ({f.estimates} estimates)"
    if f.status == "too few":
        need = "2 apart horizontally" if mode.yaw_only else "3 not on one line"
        return f"{name}: not aligned, {f.points} matched points, need {need}"
    axis, shift = _vector(f.axis), _vector(f.t)
    return (
        f"{name}: rotated {f.angle_deg:.2f} deg about ({axis}), moved ({shift}) m; "
        f"{f.points} points, rms {f.rms_m:.2f} m after"
    )


def _vector(v: np.ndarray) -> str:
    """Two decimals, without the "-0.00" of a tiny negative."""
    return ", ".join(f"{x:.2f}" if abs(x) >= 0.005 else "0.00" for x in v)
