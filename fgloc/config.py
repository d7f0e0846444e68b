"""Configuration of the estimators as pydantic models, with YAML overrides.

Every result directory gets the effective configuration written next to it (`config.yaml`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError

from factors.noise import RobustKernel
from fgloc.errors import ConfigError
from fgloc.logformat import DEFAULT_LIMITS as _LIM


class MotionConfig(BaseModel):
    """White-noise-acceleration spectral densities, m^2/s^3 per world axis.

    An indoor node's horizontal q grows with its estimated speed, from `q_static_xy` when
    still to `q_move_xy` at `speed_ref_mps` and above: a standing person keeps a tight
    constant-position model, a walker a constant-velocity one. A detected turn (TrackIO
    §3.1.2) raises it to `q_turn_xy` for `turn_hold_s`, which shortens the effective aperture.
    """

    q_static_xy: float = Field(1e-4, gt=0, description="indoor node standing still")
    q_move_xy: float = Field(1e-2, gt=0, description="indoor node walking straight")
    speed_ref_mps: float = Field(0.8, gt=0)
    q_turn_xy: float = Field(2.0, gt=0, description="while a turn is detected")
    q_z: float = Field(1e-3, gt=0, description="indoor nodes, vertical")
    q_fixed_xy: float = Field(8.0, gt=0, description="nodes with absolute fixes (the UAV)")
    q_fixed_z: float = Field(0.5, gt=0, description="nodes with absolute fixes, vertical")
    overrides: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="per node id: constant (q_xy, q_z)"
    )
    turn_detector: Literal["glr", "innovation", "off"] = Field(
        "glr",
        description="glr: a likelihood-ratio test of a velocity change on the node's ranges "
        "(fgloc.trackio.turns); innovation: the RMS change of range innovations",
    )
    turn_p_false: float = Field(1e-2, gt=0, lt=1, description="glr: false-alarm probability")
    turn_window_s: float = Field(5.0, gt=0, description="glr: ranges a test looks back over")
    turn_threshold_m: float = Field(0.85, gt=0, description="RMS change of range innovation")
    turn_hold_s: float = Field(1.0, ge=0, description="how long q stays raised")
    turn_alpha: float = Field(0.3, gt=0, le=1, description="innovation smoothing weight")
    bias_alpha: float = Field(0.05, gt=0, le=1, description="smoothing of the link bias")


class GraphConfig(BaseModel):
    """Where keyframes go. A measurement opens a keyframe at its own time unless the node's
    newest keyframe is closer than `min_keyframe_dt_s`; then it waits for the next keyframe
    and enters interpolated between the two (GP interpolation under the motion prior)."""

    min_keyframe_dt_s: float = Field(0.2, gt=0)
    defer_max_s: float = Field(0.5, gt=0, description="then open a keyframe anyway")


class RangeConfig(BaseModel):
    sigma_m: float = Field(0.10, gt=0, description="default when a record has no sigma")
    sigma_floor_m: float = Field(0.05, gt=0, description="no range is trusted more than this")
    extra_sigma_m: float = Field(
        0.15, ge=0, description="added in quadrature: NLOS excess and multipath indoors"
    )
    kernel: RobustKernel = RobustKernel.HUBER
    kernel_k: float = Field(1.5, gt=0, description="kernel width in sigmas")
    long_kernel_k: float = Field(
        0.75, gt=0, description="batch: kernel width for ranges longer than the solution's (NLOS)"
    )


class TdoaConfig(BaseModel):
    """TDoAs of a tag (PnPLoc). Its TDoAs are differences of its arrivals from the anchors,
    and an arrival's error (NLOS excess, a misdetected first path) is shared by every TDoA
    with that anchor while it persists: over `coherence_s`, n TDoAs among m anchors carry
    about m - 1 independent errors, so each one's variance is scaled by n / (m - 1).

    Every estimate from TDoAs carries the anchors used and their GDOP; beyond `max_gdop` it
    is flagged `poor_geometry` (5: where GNSS calls geometry no better than fair). Anchor
    selection (PnPLoc §II-E) is off unless `min_rx_dbm` or `max_anchors` is set."""

    coherence_s: float = Field(1.0, gt=0, description="how long an arrival error persists")
    min_rx_dbm: float | None = Field(
        None, description="anchor selection: drop a TDoA heard weaker than this (dBm)"
    )
    max_anchors: int | None = Field(
        None, ge=3, description="anchor selection: at most this many, the best-GDOP subset"
    )
    max_gdop: float | None = Field(
        5.0, gt=0, description="an estimate whose anchors' GDOP is worse than this is flagged"
    )


class FixConfig(BaseModel):
    """Absolute fixes (GPS) err by a bias that wanders slowly, plus white noise. The bias is a
    state per node: its prior sigma is the fix's own sigma, it random-walks between steps
    (or, with `bias_tau_s`, is a Gauss-Markov process of that sigma; the walk is then unused)."""

    sigma_m: float = Field(3.0, gt=0, description="default when a fix has no sigma")
    bias: bool = Field(True, description="model the wandering error as a state")
    white_sigma_m: float = Field(0.5, gt=0, description="white part of the fix error")
    bias_tau_s: float = Field(
        0.0, ge=0, description="correlation time of the bias (Gauss-Markov); 0: a random walk"
    )
    bias_walk_m_sqrt_s: float = Field(0.3, gt=0, description="the random walk, if bias_tau_s 0")
    bias_step_s: float = Field(1.0, gt=0, description="one bias state per this many seconds")


class AltitudeConfig(BaseModel):
    sigma_m: float = Field(0.5, gt=0, description="default when an altitude has no sigma")


class AnchorConfig(BaseModel):
    exact_sigma_m: float = Field(
        1e-3, gt=0, description="prior sigma of an anchor surveyed as exact (sigma 0 or absent)"
    )


class InitConfig(BaseModel):
    """When a node not yet in the graph may enter it (the first synthetic aperture)."""

    aperture_s: float = Field(3.0, gt=0, description="how much history the solver uses")
    retry_s: float = Field(0.5, gt=0, description="how often a waiting node is tried again")
    solves_per_round: int = Field(1, ge=1, description="online: aperture solves per round")
    settle_s: float = Field(1.0, ge=0, description="a node serves others after tracking this long")
    other_sigma_m: float = Field(0.1, ge=0, description="added to range sigma: other end, NLOS")
    moving_delta_cost: float = Field(
        6.0, gt=0, description="how much better a moving fit must be than a static one"
    )
    min_prior_sigma_m: float = Field(1.0, gt=0, description="the entry prior is never tighter")
    prior_inflation: float = Field(1.5, ge=1, description="sigma multiplier of the entry prior")
    vel_sigma_mps: float = Field(1.5, gt=0, description="velocity prior of a node entering")


class OnlineConfig(BaseModel):
    lag_s: float = Field(3.0, gt=0, description="fixed-lag window")
    marginalize_every_s: float = Field(
        1.0, gt=0, description="marginalise old states in batches this far apart"
    )
    round_period_s: float = Field(1.0 / 6.0, gt=0, description="one update per ranging round")
    silence_s: float = Field(
        5.0, gt=0, description="a UAV without fixes or an anchor unranged this long is reported"
    )
    hop_window_s: float = Field(
        0.5, gt=0, description="a node's hop is from the links heard in this long (piggyback delay)"
    )
    relinearize_threshold: float = Field(0.1, gt=0, description="m (velocities: twice, m/s)")
    relinearize_skip: int = Field(5, ge=1)
    coast_s: float = Field(2.0, ge=0, description="report a node not measured for this long")
    lost_s: float = Field(10.0, gt=0, description="then drop it and re-initialise on return")
    bridge_sigma_m: float = Field(
        3.0,
        gt=0,
        description="a silent node whose predicted position sigma passes this re-enters fresh "
        "(beyond it a linearisation point is no longer a guess worth keeping)",
    )
    covariance: bool = Field(
        True, description="report covariances (the gates use a few marginals per round either way)"
    )
    covariances_per_round: int = Field(
        2, ge=1, description="marginals recomputed per round (the stalest first); others propagated"
    )
    engine: Literal["joint", "decoupled", "tagfilter"] = Field(
        "joint",
        description="joint: one graph of every state; decoupled: the UAV in a graph of its own "
        "and the nodes in shards (fgloc/estimator/decoupled.py), linear in nodes; tagfilter: "
        "PnPLoc tags, each its own filter over its TDoAs (fgloc/pnploc/tag.py)",
    )
    shard_nodes: int = Field(16, ge=1, description="decoupled: nodes per shard at most")
    workers: int = Field(1, ge=1, description="decoupled, tagfilter: processes the graphs run in")


class BatchConfig(BaseModel):
    relinearize_threshold: float = Field(0.05, gt=0, description="m (velocities: twice, m/s)")
    relinearize_skip: int = Field(3, ge=1)
    update_every_s: float = Field(
        0.0, ge=0, description="solver updates this far apart (0: every round, most accurate)"
    )
    final_iterations: int = Field(3, ge=0, description="relinearising passes after the last data")
    refine_passes: int = Field(
        5, ge=0, description="final LM solves, ranges re-weighed between them (0: iSAM2's as is)"
    )
    covariance: bool = Field(
        True, description="report covariances (the gates use a few marginals per round either way)"
    )
    covariance_every_s: float = Field(
        1.0, gt=0, description="marginals per node this far apart; estimates take the nearest"
    )
    chunk_s: float = Field(
        0.0, ge=0, description="smooth the log in chunks this long (0: the whole log at once)"
    )
    overlap_s: float = Field(20.0, ge=0, description="data each chunk reads beyond its span")
    workers: int = Field(1, ge=1, description="processes smoothing chunks side by side")


class LimitsConfig(BaseModel):
    """Physical plausibility bands of the log reader (docs/safety.md): a record with a value
    outside them is a bad line, counted by reason (an error under --strict), never estimator
    input. Defaults are `fgloc.logformat.Limits`."""

    max_range_m: float = Field(_LIM.max_range_m, gt=0, description="range, peer, |tdoa|")
    max_coord_m: float = Field(_LIM.max_coord_m, gt=0, description="|x|, |y|, odometry delta")
    max_height_m: float = Field(_LIM.max_height_m, gt=0, description="|z|, altitude, region z")
    min_sigma_m: float = Field(_LIM.min_sigma_m, gt=0, description="any sigma in metres")
    max_sigma_m: float = Field(_LIM.max_sigma_m, gt=0)
    min_sigma_rad: float = Field(_LIM.min_sigma_rad, gt=0, description="any sigma in radians")
    max_sigma_rad: float = Field(_LIM.max_sigma_rad, gt=0)
    max_angle_rad: float = Field(_LIM.max_angle_rad, gt=0, description="measured angles")
    max_interval_s: float = Field(_LIM.max_interval_s, gt=0, description="twr_overheard")
    max_abs_rx_dbm: float = Field(_LIM.max_abs_rx_dbm, gt=0)


class EstimatorConfig(BaseModel):
    graph: GraphConfig = GraphConfig()
    motion: MotionConfig = MotionConfig()
    range: RangeConfig = RangeConfig()
    fix: FixConfig = FixConfig()
    tdoa: TdoaConfig = TdoaConfig()
    altitude: AltitudeConfig = AltitudeConfig()
    anchor: AnchorConfig = AnchorConfig()
    init: InitConfig = InitConfig()
    online: OnlineConfig = OnlineConfig()
    batch: BatchConfig = BatchConfig()
    limits: LimitsConfig = LimitsConfig()


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, **overrides: Any) -> EstimatorConfig:
    """The defaults, overridden by a YAML file (any subset of fields) and then by `overrides`."""
    data: dict[str, Any] = EstimatorConfig().model_dump(mode="json")
    if path is not None:
        try:
            loaded = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"cannot read config {path}: {err}") from err
        if not isinstance(loaded, dict):
            raise ConfigError(f"config {path} must be a mapping of sections")
        data = _merge(data, loaded)
    data = _merge(data, overrides)
    try:
        return EstimatorConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"invalid configuration: {err}") from err


def config_yaml(config: EstimatorConfig) -> str:
    """The effective configuration as YAML: what `config.yaml` next to every result holds."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
