"""The measurement registry: a model's factor and Jacobians, and a type the frontend has no
policy for (TDoA) reaching the graph through the generic builder path."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors.registry import MODELS, model_of
from factors.tdoa import tdoa_factor, tdoa_residual
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Range, Record, Tdoa
from fgloc.estimator.batch import BatchSmoother
from fgloc.pipeline.loop import SYSTEMS
from tests.helpers import anchors_square

RNG = np.random.default_rng(11)
TRUE_P = np.array([7.0, 12.0, 1.2])
DEFERRED_TDOA = "deferred: tdoa (waits for the next keyframe)"


def test_tdoa_jacobians_match_numerical() -> None:
    p_tag, p_a, p_b = RNG.normal(0, 5, 3), RNG.normal(0, 5, 3), RNG.normal(0, 5, 3)
    _, H_tag, H_a, H_b = tdoa_residual(p_tag, p_a, p_b, 1.3)
    for H, which in ((H_tag, 0), (H_a, 1), (H_b, 2)):

        def res(x: np.ndarray, which: int = which) -> np.ndarray:
            args = [p_tag, p_a, p_b]
            args[which] = x
            return tdoa_residual(args[0], args[1], args[2], 1.3)[0]

        numerical = numericalDerivative11(res, [p_tag, p_a, p_b][which], 1e-6)
        np.testing.assert_allclose(H, numerical, atol=1e-7)


def test_tdoa_factor_error_is_the_difference_of_distances() -> None:
    values = gtsam.Values()
    for key, p in ((1, [0.0, 0.0, 0.0]), (2, [3.0, 4.0, 0.0]), (3, [0.0, 0.0, 10.0])):
        values.insert(key, np.array(p))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    factor = tdoa_factor(1, 2, 3, 5.0, noise)  # |b| - |a| = 10 - 5: zero error
    assert factor.error(values) < 1e-18
    assert tdoa_factor(1, 2, 3, 4.0, noise).error(values) == np.float64(0.5)


def test_every_registered_model_names_its_ends_and_builds_on_their_keys() -> None:
    assert {"range", "altitude", "tdoa"} <= set(MODELS)
    assert model_of("no such record") is None
    tdoa = Tdoa(1.0, "tag", "a0", "a1", 0.7)
    assert MODELS["tdoa"].nodes(tdoa) == ("tag", "a0", "a1")
    assert MODELS["tdoa"].measured(tdoa).tolist() == [0.7]


def _log(tdoa_sigma_m: float | None, seed: int = 0) -> list[Record]:
    """A static tag that ranges four anchors coarsely (sigma 0.5 m) and hears TDoAs between
    anchor pairs finely (sigma 0.05 m), off the keyframe times (so some are interpolated)."""
    rng = np.random.default_rng(seed)
    anchors = anchors_square()
    records: list[Record] = list(anchors)
    xyz = {a.id: np.asarray(a.xyz) for a in anchors}
    for t in np.arange(0.0, 30.0, 0.25):
        for a in anchors:
            d = float(np.linalg.norm(TRUE_P - xyz[a.id]))
            records.append(Range(float(t), "tag", a.id, d + rng.normal(0, 0.5), 0.5))
        if tdoa_sigma_m is None:
            continue
        for i, (a, b) in enumerate((("a0", "a1"), ("a1", "a2"), ("a2", "a3"), ("a3", "a0"))):
            diff = np.linalg.norm(TRUE_P - xyz[b]) - np.linalg.norm(TRUE_P - xyz[a])
            z = float(diff + rng.normal(0, tdoa_sigma_m))
            records.append(Tdoa(float(t) + 0.03 * (i + 1), "tag", a, b, z, tdoa_sigma_m))
    return records


def _error_m(records: list[Record]) -> tuple[float, dict[str, int]]:
    result = BatchSmoother(EstimatorConfig(), plugins=SYSTEMS).smooth(records)
    late = [e for e in result.estimates if e.id == "tag" and e.t > 10.0]
    errors = [np.linalg.norm((np.asarray(e.xyz) - TRUE_P)[:2]) for e in late]
    return float(np.median(errors)), result.counts


def test_tdoa_records_go_into_the_graph_and_sharpen_a_tag() -> None:
    ranges_only, _ = _error_m(_log(None))
    with_tdoa, counts = _error_m(_log(0.05))
    into_graph = sum(n for k, n in counts.items() if k in ("used: tdoa", DEFERRED_TDOA))
    assert into_graph > 400  # of 480: those before the tag entered are counted unused
    assert with_tdoa < 0.2 * ranges_only  # measured: 0.17 -> 0.007 m


def _ranges_then_tdoas(switch_s: float, end_s: float) -> list[Record]:
    """Ranges to four anchors until `switch_s`, then TDoAs only, until `end_s`."""
    records = [r for r in _log(0.05) if not isinstance(r, Range | Tdoa) or r.t < switch_s]
    tdoas = [r for r in _log(0.05, seed=1)[4:] if isinstance(r, Tdoa) and r.t >= switch_s]
    shifted = [Tdoa(r.t, r.tag, r.a, r.b, r.tdoa, r.sigma) for r in tdoas if r.t < end_s]
    return records + shifted


def test_a_tag_hearing_only_tdoas_stays_tracked() -> None:
    records = _ranges_then_tdoas(switch_s=6.0, end_s=30.0)
    result = BatchSmoother(EstimatorConfig(), plugins=SYSTEMS).smooth(records)
    last = max(e.t for e in result.estimates if e.id == "tag")
    assert last > 29.0  # not retired as lost at 6 s + lost_s
    assert not any("before its nodes" in k for k in result.counts if result.counts[k] > 10)


def test_a_tdoa_naming_a_node_twice_or_only_anchors_is_counted_not_used() -> None:
    records = _log(None)
    bad = [
        Tdoa(5.01, "tag", "a1", "a1", 0.0, 0.05),
        Tdoa(5.02, "tag", "tag", "a1", 3.0, 0.05),
        Tdoa(5.03, "a0", "a1", "a2", 3.0, 0.05),
    ]
    result = BatchSmoother(EstimatorConfig(), plugins=SYSTEMS).smooth(records + bad)
    assert result.counts["unused: tdoa naming a node twice or only anchors"] == 3
    assert any(e.id == "tag" for e in result.estimates)
