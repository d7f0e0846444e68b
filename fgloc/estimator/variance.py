"""Variance components: each measurement type's sigma scale, estimated from its residuals.

A log's declared sigmas are starting values. A user may declare odometry ten times too
tight, ranges ten times too loose, or the other way round. The solution then weighs one type
against another wrongly, and no single number fixes every log. So, per group of rows (range,
odometry translation, odometry heading, ...), the scale `s_g` that makes the group's
whitened residuals as large as its share of the redundancy:

    s_g^2 = e_g' e_g / r_g,    r_g = n_g - tr(N^-1 J_g' J_g)

The sum runs over the group's whitened rows. `e` and `J` are the residuals and the Jacobian
of the solution's linearisation; the robust kernels' weights are in both, so outliers do not
inflate a sigma. `N = J'J`. `r_g` is the group's redundancy: rows minus what the unknowns use
of them. A group that is all the unknowns have (one odometry step between two poses and
nothing else) has no redundancy, and says nothing of its own sigma. This is Foerstner's
estimator (Foerstner 1979; Koch, "Parameter estimation and hypothesis testing in linear
models", 1999, sec. 3.6). Iterated with the solution, it converges to the
restricted-maximum-likelihood (REML) scales.

The redundancies are Hutchinson's estimates of the diagonal sums of the residual projector
`R = I - J N^-1 J'`: `r_g = E[z_g' (R z)_g]` over random signs `z`. `R` is a projector, so the
estimate's variance is at most `2 r_g / PROBES`: 64 probes give a group of redundancy 80 to
about 2 %, and tests/test_variance.py holds them to the exact traces. Exact traces cost a
solve per row; these cost one sparse LU of `N` (SciPy's SuperLU) and one solve of `PROBES`
columns. The probes are seeded: the same log gives the same scales.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.sparse.linalg import splu

from factors import huber_weights

PROBES = 64  # Hutchinson probes of the redundancies
SOLVE_COLUMNS = 32  # keys whose marginals one solve takes (its right-hand side's width)
PROBE_SEED = 20261224
MIN_REDUNDANCY = 1.0  # a group with less says nothing of its scale: not moved
DETERMINED_REDUNDANCY = 10.0  # a group with this much has its scale to about 20 % (reported)
STEP_LIMIT = 10.0  # one round changes a scale by at most this factor
SCALE_LIMITS = (1e-3, 1e3)  # of the declared sigmas


@dataclass(frozen=True)
class GroupScale:
    """One group's estimated sigma factor against the sigmas it was solved with."""

    name: str
    rows: int
    redundancy: float
    factor: float  # sqrt(e'e / r): 1 where the sigmas fit the residuals
    usable: bool  # redundancy enough to move the scale (MIN_REDUNDANCY)
    determined: bool  # and to know it to about 20 % (DETERMINED_REDUNDANCY)


def group_factors(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    labels: np.ndarray,
    names: Sequence[str],
    chain: bool = False,
) -> list[GroupScale]:
    """Each group's sigma factor at `values`. `labels[i]` is the group (an index into
    `names`) of the graph's whitened row `i`, in factor order; -1 marks rows of no group
    (priors that fix the gauge). `chain`: see `InformationLU`. A singular system raises
    RuntimeError."""
    jac, b = whitened_system(graph, values, len(labels))
    try:
        lu = InformationLU(jac, chain)
    except RuntimeError as err:
        raise RuntimeError(f"variance components: a singular system ({err})") from err
    probes = np.random.default_rng(PROBE_SEED).choice([-1.0, 1.0], size=(len(labels), PROBES))
    projected = probes - jac @ lu.solve(np.asarray(jac.T @ probes))  # R z
    per_row = np.mean(probes * projected, axis=1)  # each row's share of the redundancy
    out = []
    for g, name in enumerate(names):
        rows = np.flatnonzero(labels == g)
        redundancy = float(np.sum(per_row[rows]))
        usable = len(rows) > 0 and redundancy >= MIN_REDUNDANCY
        factor = float(np.sqrt(np.sum(b[rows] ** 2) / redundancy)) if usable else 1.0
        determined = redundancy >= DETERMINED_REDUNDANCY
        out.append(GroupScale(name, len(rows), redundancy, factor, usable, determined))
    return out


class InformationLU:
    """A sparse LU of the information matrix N = J'J, for solves with N.

    By default SuperLU orders N itself (MMD on N + N': N is symmetric, 50x less fill than its
    default on Plaza1). With `chain`, the graph is a chain of states in key order plus a few
    unknowns that many states share (anchors, biases): those columns (each coupled to more
    than `DENSE_SHARE` of the unknowns) are moved last and the rest kept in order, which leaves no
    fill but the shared columns' (LIAS mid, 310,000 ranges: 0.3 s against 6 s)."""

    DENSE_SHARE = 0.05

    def __init__(self, jac: csr_matrix, chain: bool = False) -> None:
        normal = csc_matrix(jac.T @ jac)
        self.order: np.ndarray | None = None
        if chain:
            dense = np.diff(normal.indptr) > self.DENSE_SHARE * normal.shape[0]
            self.order = np.concatenate([np.flatnonzero(~dense), np.flatnonzero(dense)])
            normal = csc_matrix(normal[self.order][:, self.order])
        if chain:  # N is positive definite: its diagonal pivots keep the order's sparsity
            self._lu = splu(normal, permc_spec="NATURAL", diag_pivot_thresh=0.0)
        else:
            self._lu = splu(normal, permc_spec="MMD_AT_PLUS_A")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        if self.order is None:
            return np.asarray(self._lu.solve(rhs))
        out = np.empty_like(rhs, dtype=float)
        out[self.order] = self._lu.solve(rhs[self.order])
        return out


def whitened_system(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_rows: int
) -> tuple[csr_matrix, np.ndarray]:
    """The whitened (and robust-weighted) Jacobian and right-hand side of the graph's
    linearisation at `values`, rows in factor order."""
    triplets = np.asarray(graph.linearize(values).sparseJacobian_())
    rows = triplets[0].astype(np.int64) - 1
    cols = triplets[1].astype(np.int64) - 1
    vals = triplets[2]
    rhs_col = int(cols.max())
    is_rhs = cols == rhs_col
    b = np.zeros(n_rows)
    b[rows[is_rhs]] = vals[is_rhs]
    jac = csr_matrix((vals[~is_rhs], (rows[~is_rhs], cols[~is_rhs])), shape=(n_rows, rhs_col))
    return jac, b


def updated_scales(scales: np.ndarray, found: Sequence[GroupScale]) -> np.ndarray:
    """The next round's sigma scales: each usable group's times its factor, moved at most
    `STEP_LIMIT` either way, within `SCALE_LIMITS`. A group with less redundancy than
    `DETERMINED_REDUNDANCY` is only loosened, never tightened. Its residuals can show it too
    tight, but a tighter sigma takes still more of the redundancy. That is iterated variance
    components' known failure on such groups: a sigma that collapses towards 0 (seen on
    Plaza1's odometry heading, a redundancy of a few in its 9,656 rows). Plain steps converge
    slowly where a factor hardly depends on its scale, as on Plaza1's odometry declared ten
    times too loose: a few per cent a round, hence up to 25 rounds. Secant steps, tried on
    it, overshot on the factors' noise and took no fewer."""
    out = np.array(scales, dtype=float)
    for g, group in enumerate(found):
        if group.usable:
            factor = group.factor if group.determined else max(group.factor, 1.0)
            step = float(np.clip(factor, 1 / STEP_LIMIT, STEP_LIMIT))
            out[g] = float(np.clip(out[g] * step, *SCALE_LIMITS))
    return out


def noise_report(
    names: Sequence[str], scales: np.ndarray, found: Sequence[GroupScale]
) -> dict[str, dict[str, float | bool | None]]:
    """status.json's `calibration.noise_scale`: per type, the factor on its declared sigmas
    and the redundancy it was fitted from (not determined: kept where it was)."""
    by_name = {f.name: f for f in found}
    out: dict[str, dict[str, float | bool | None]] = {}
    for name, scale in zip(names, scales, strict=True):
        f = by_name.get(name)
        out[name] = {
            "scale": round(float(scale), 4),
            "redundancy": None if f is None else round(f.redundancy, 1),
            "determined": f is not None and f.determined,
        }
    return out


def robust_line(
    x: np.ndarray, y: np.ndarray, sigma: np.ndarray, k: float = 1.5, rounds: int = 10
) -> tuple[float, float, np.ndarray]:
    """y = a x + b by Huber IRLS; (a, b) and their covariance."""
    design = np.column_stack([x, np.ones_like(x)])
    w = 1.0 / sigma**2
    coef = np.array([1.0, 0.0])
    for _ in range(rounds):
        wd = design * w[:, None]
        coef = np.linalg.solve(design.T @ wd, wd.T @ y)
        z = (y - design @ coef) / sigma
        w = huber_weights(z, k) / sigma**2
    z = (y - design @ coef) / sigma
    dof = max(len(y) - 2, 1)
    scale2 = max(float(np.sum(w * sigma**2 * z**2)) / dof, 1.0)  # the residuals' own spread
    cov = scale2 * np.linalg.inv(design.T @ (design * w[:, None]))
    return float(coef[0]), float(coef[1]), cov


def marginal_covariances(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    keys: Sequence[int],
    chain: bool = False,
) -> list[np.ndarray]:
    """Each of `keys`' marginal covariance at `values`, in its tangent space (what
    `gtsam.Marginals` gives), from one sparse LU of the information matrix J'J and one solve
    for the keys' columns. `gtsam.Marginals` orders the whole graph by COLAMD first: 13 of its
    19 s on a body graph of 310,000 ranges (LIAS mid). `chain`: see `InformationLU`. The
    Jacobian's columns follow the graph's keys in ascending order, each its dimension wide
    (GTSAM's default ordering). A singular system raises RuntimeError."""
    n_rows = sum(graph.at(i).dim() for i in range(graph.size()) if graph.exists(i))
    jac, _ = whitened_system(graph, values, n_rows)
    zero = values.zeroVectors()
    offset: dict[int, tuple[int, int]] = {}
    col = 0
    for key in sorted(graph.keys()):
        dim = int(zero.at(key).shape[0])
        offset[key] = (col, dim)
        col += dim
    if col != jac.shape[1]:
        raise RuntimeError("marginals: the Jacobian's columns are not the graph's keys")
    try:
        lu = InformationLU(jac, chain)
    except RuntimeError as err:
        raise RuntimeError(f"marginals: a singular system ({err})") from err
    picked = [offset[k] for k in keys]
    out: list[np.ndarray] = []
    for first in range(0, len(picked), SOLVE_COLUMNS):  # bounded memory: a few columns a solve
        batch = picked[first : first + SOLVE_COLUMNS]
        width = sum(d for _, d in batch)
        unit = np.zeros((col, width))
        at = 0
        for start, dim in batch:
            unit[start : start + dim, at : at + dim] = np.eye(dim)
            at += dim
        solved = lu.solve(unit)
        at = 0
        for start, dim in batch:
            block = solved[start : start + dim, at : at + dim]
            out.append(0.5 * (block + block.T))
            at += dim
    return out


def variance_factor(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """The a-posteriori variance factor: twice the cost per degree of freedom, at least 1."""
    rows = sum(graph.at(i).dim() for i in range(graph.size()) if graph.exists(i))
    dof = max(rows - values.dim(), 1)
    return max(2.0 * graph.error(values) / dof, 1.0)
