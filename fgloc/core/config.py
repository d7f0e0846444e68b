"""Configuration of the estimators as pydantic models, with YAML overrides.

Every result directory gets the effective configuration written next to it (`config.yaml`).
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

from factors.noise import RobustKernel
from fgloc.core.config_sections import (
    AnchoredConfig,
    BodyConfig,
    Section,
    SelfCheckConfig,
    StillnessConfig,
)
from fgloc.core.errors import ConfigError
from fgloc.core.limits import DEFAULT_LIMITS as _LIM

__all__ = ["AnchoredConfig", "BodyConfig", "Section", "SelfCheckConfig", "StillnessConfig"]


class MotionConfig(Section):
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
        "(fgloc.systems.trackio.turns); innovation: the RMS change of range innovations",
    )
    turn_p_false: float = Field(
        1e-3,
        gt=0,
        lt=1,
        description="glr: false-alarm probability of one test (two a second: at most 0.12 "
        "false alarms per node-minute)",
    )
    turn_window_s: float = Field(5.0, gt=0, description="glr: ranges a test looks back over")
    turn_scale: Literal["estimated", "declared"] = Field(
        "estimated",
        description="glr: score the test at the residuals' robust scale with the Huber "
        "drop's dispersion (estimated) or at the ranges' declared sigmas (declared)",
    )
    turn_jump_check: bool = Field(
        False,
        description="glr: also raise the motion noise on a jump of the range innovations "
        "(the innovation detector beside the test: a state gone stale over a gap)",
    )
    turn_threshold_m: float = Field(0.85, gt=0, description="RMS change of range innovation")
    turn_hold_s: float = Field(1.0, ge=0, description="how long q stays raised")
    turn_alpha: float = Field(0.3, gt=0, le=1, description="innovation smoothing weight")
    bias_alpha: float = Field(0.05, gt=0, le=1, description="smoothing of the link bias")
    velocity_tau_s: float = Field(
        0.0,
        ge=0,
        description="indoor nodes: a velocity forgotten over this time constant (a "
        "Gauss-Markov velocity, `velocity_sigma_mps` stationary), 0: off",
    )
    velocity_sigma_mps: float = Field(1.0, gt=0, description="stationary speed of that velocity")
    velocity_decay: Literal["prior", "exact"] = Field(
        "prior",
        description="prior: a zero-velocity prior per keyframe (its pull per second "
        "1 / (sigma_v^2 tau)) on the white-noise-acceleration model; exact: an integrated "
        "Ornstein-Uhlenbeck motion prior (q = 2 sigma_v^2 / tau, not grown with speed)",
    )


class GraphConfig(Section):
    """Where keyframes go. A measurement opens a keyframe at its own time unless the node's
    newest keyframe is closer than `min_keyframe_dt_s`; then it waits for the next keyframe
    and enters interpolated between the two (GP interpolation under the motion prior)."""

    min_keyframe_dt_s: float = Field(0.2, gt=0)
    defer_max_s: float = Field(0.5, gt=0, description="then open a keyframe anyway")


class RangeConfig(Section):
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

    def sigma_of(self, declared_m: float | None) -> float:
        """A range's sigma as it goes in: its own (or `sigma_m`), floored, plus the extra."""
        floored = max(declared_m or self.sigma_m, self.sigma_floor_m)
        return float(np.hypot(floored, self.extra_sigma_m))


class TdoaConfig(Section):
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
    arrival_weights: bool = Field(
        False, description="weigh TDoAs by a robust fit of their ends' arrivals (arrivals.py)"
    )
    anchor_check: bool = Field(
        True, description="set aside an anchor whose TDoAs are far worse than the others'"
    )
    noise_scale_tau_s: float | None = Field(
        None, gt=0, description="estimate each tag's TDoA noise scale over this time (s)"
    )
    # the graph engine's decision units (fgloc.systems.pnploc; the tag filter's are its own)
    entry_max_scale: float = Field(
        25.0, ge=1.0, description="a TDoA-only entry fits its noise scale up to this (1: off)"
    )
    misfit_reentry: bool = Field(True, description="re-enter a tag its TDoAs stopped fitting")
    turn_test: bool = Field(True, description="find a walking tag's turns from its TDoAs")


class FixConfig(Section):
    """Absolute fixes (GPS) err by a bias that wanders slowly, plus white noise. The bias is a
    state per node: its prior sigma is the fix's own sigma, it random-walks between steps
    (or, with `bias_tau_s`, is a Gauss-Markov process of that sigma; the walk is then unused)."""

    sigma_m: float = Field(3.0, gt=0, description="default when a fix has no sigma")
    bias: bool = Field(True, description="model the wandering error as a state")
    white_sigma_m: float = Field(0.5, gt=0, description="white part of the fix error")
    bias_tau_s: float = Field(
        0.0, ge=0, description="correlation time of the bias (Gauss-Markov); 0: a random walk"
    )
    bias_walk_m_sqrt_s: float = Field(
        0.3, gt=0, description="the random walk, if bias_tau_s 0 (the estimate's prior)"
    )
    bias_walk_estimate: bool = Field(
        True, description="fit each node's walk to its fixes (with bias on, bias_tau_s 0)"
    )
    bias_walk_window_s: float = Field(60.0, gt=0, description="the fixes the walk is fitted to")
    bias_walk_lags_s: tuple[float, float] = Field(
        (1.0, 10.0), description="the lags (s) the walk's variogram is fitted over"
    )
    bias_walk_prior_s: float = Field(
        10.0, gt=0, description="seconds of fixes the configured walk is worth in the fit"
    )
    bias_walk_tighten: bool = Field(
        False, description="let the fitted walk go below the configured one (else its floor)"
    )
    bias_step_s: float = Field(1.0, gt=0, description="one bias state per this many seconds")
    jump_check: bool = Field(
        True, description="set aside fixes far off the node's estimate (fgloc.estimator.fixcheck)"
    )
    jump_level: float = Field(
        8.0,
        gt=0,
        description="a jump: this many times the recent innovations' spread off their level",
    )
    jump_window_s: float = Field(10.0, gt=0, description="the innovations a level is taken over")
    jump_hold_s: float = Field(
        15.0, gt=0, description="a jump lasting this long is the receiver's new level"
    )

    @model_validator(mode="after")
    def _lags_a_band(self) -> FixConfig:
        low, high = self.bias_walk_lags_s
        if not 0.0 <= low < high or high > self.bias_walk_window_s:
            raise ValueError(
                f"bias_walk_lags_s ({low:g}, {high:g}) must be a band 0 <= low < high within "
                f"bias_walk_window_s ({self.bias_walk_window_s:g})"
            )
        return self


class AltitudeConfig(Section):
    sigma_m: float = Field(0.5, gt=0, description="default when an altitude has no sigma")


class AnchorConfig(Section):
    exact_sigma_m: float = Field(
        1e-3, gt=0, description="prior sigma of an anchor surveyed as exact (sigma 0 or absent)"
    )


class InitConfig(Section):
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


class OnlineConfig(Section):
    lag_s: float = Field(3.0, gt=0, description="fixed-lag window")
    marginalize_every_s: float = Field(
        1.0, gt=0, description="marginalise old states in batches this far apart"
    )
    round_period_s: float = Field(1.0 / 6.0, gt=0, description="one update per ranging round")
    silence_s: float = Field(
        5.0, gt=0, description="a UAV without fixes or an anchor unranged this long is reported"
    )
    hop_window_s: float = Field(
        0.5, gt=0, description="a link heard this recently is alive (piggyback delay)"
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
    noise_scales: bool = Field(
        True,
        description="pose graphs: each measurement type's sigma scale fitted to its residuals "
        "(variance components); the declared sigmas are the start",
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


class BatchConfig(Section):
    relinearize_threshold: float = Field(0.05, gt=0, description="m (velocities: twice, m/s)")
    relinearize_skip: int = Field(3, ge=1)
    update_every_s: float = Field(
        0.0, ge=0, description="solver updates this far apart (0: every round, most accurate)"
    )
    causal_lag_s: float = Field(
        10.0,
        ge=0,
        description="the causal pass's window (s): iSAM2 over this much, old states leave "
        "(time per record constant from start to end); 0: iSAM2 over the whole history",
    )
    final_iterations: int = Field(
        3, ge=0, description="relinearising passes after the last data (whole-history pass)"
    )
    refine_passes: int = Field(
        5, ge=0, description="final LM solves, ranges re-weighed between them (0: iSAM2's as is)"
    )
    covariance: bool = Field(
        True, description="report covariances (the gates use a few marginals per round either way)"
    )
    noise_scales: bool = Field(
        True,
        description="pose graphs: each measurement type's sigma scale fitted to its residuals "
        "(variance components); the declared sigmas are the start",
    )
    covariance_every_s: float = Field(
        1.0, gt=0, description="marginals per node this far apart; estimates take the nearest"
    )
    chunk_s: float = Field(
        0.0, ge=0, description="smooth the log in chunks this long (0: the whole log at once)"
    )
    overlap_s: float = Field(20.0, ge=0, description="data each chunk reads beyond its span")
    workers: int = Field(1, ge=1, description="processes smoothing chunks side by side")


class LimitsConfig(Section):
    """Physical plausibility bands of the log reader (docs/safety.md): a record with a value
    outside them is a bad line, counted by reason (an error under --strict), never estimator
    input. Defaults are `fgloc.core.limits.Limits`. Each band may be widened only up to a hard
    cap (`le`, `ge`) within which the estimator's arithmetic stays finite and determined:
    beyond it a value overflows a square or swamps every other measurement's weight."""

    max_range_m: float = Field(_LIM.max_range_m, gt=0, le=1e5, description="range, peer, |tdoa|")
    max_coord_m: float = Field(
        _LIM.max_coord_m, gt=0, le=1e6, description="|x|, |y|, odometry delta"
    )
    max_height_m: float = Field(
        _LIM.max_height_m, gt=0, le=1e5, description="|z|, altitude, region z"
    )
    min_sigma_m: float = Field(_LIM.min_sigma_m, ge=1e-6, description="any sigma in metres")
    max_sigma_m: float = Field(_LIM.max_sigma_m, gt=0, le=1e5)
    min_sigma_rad: float = Field(_LIM.min_sigma_rad, ge=1e-9, description="any sigma in radians")
    max_sigma_rad: float = Field(_LIM.max_sigma_rad, gt=0, le=100.0)
    max_angle_rad: float = Field(_LIM.max_angle_rad, gt=0, le=100.0, description="measured angles")
    max_interval_s: float = Field(_LIM.max_interval_s, gt=0, le=60.0, description="twr_overheard")
    max_abs_rx_dbm: float = Field(_LIM.max_abs_rx_dbm, gt=0, le=1e4)

    @model_validator(mode="after")
    def _bands_not_empty(self) -> LimitsConfig:
        for low, high in (("min_sigma_m", "max_sigma_m"), ("min_sigma_rad", "max_sigma_rad")):
            if getattr(self, low) >= getattr(self, high):
                raise ValueError(
                    f"{low} ({getattr(self, low):g}) must be below {high} "
                    f"({getattr(self, high):g}): no sigma could pass"
                )
        return self


class NlosConfig(Section):
    """NLOS as a mixture likelihood (`fgloc.estimator.nlos`): a range's weight is its
    posterior of line of sight against a positive excess (exponential, its share and mean
    estimated from the data, per link on top of a global share) and a uniform gross error."""

    enabled: bool = Field(True, description="online: weigh ranges by the mixture, not Huber")
    prior_share: float = Field(0.2, gt=0, lt=1, description="NLOS share before any data")
    prior_mean_m: float = Field(0.5, gt=0, description="mean NLOS excess before any data")
    min_mean_m: float = Field(0.1, gt=0, description="the estimated mean excess at least")
    prior_weight: float = Field(50.0, gt=0, description="ranges the priors are worth")
    forget_s: float = Field(30.0, gt=0, description="the global estimates forget over this")
    em_iterations: int = Field(
        3, ge=0, description="EM iterations a round over the recent ranges (0: streaming only)"
    )
    link_tau_s: float = Field(10.0, gt=0, description="a link's own share forgets over this")
    link_prior_weight: float = Field(
        5.0, gt=0, description="ranges the global share is worth in a link's"
    )
    outlier_share: float = Field(0.01, gt=0, lt=0.5, description="gross errors")
    outlier_width_m: float = Field(20.0, gt=0, description="over which a gross error falls")
    min_weight: float = Field(0.02, gt=0, le=1, description="no range weighs less")
    node_scale: bool = Field(False, description="fit each node's residual scale at the estimate")
    scale_prior_weight: float = Field(
        20.0, gt=0, description="ranges a node's prior scale of one is worth"
    )
    link_excess: bool = Field(
        False, description="online: each link's persistent excess estimated and taken off"
    )
    excess_ends: bool = Field(
        True, description="... less what its ends' own uncertainty explains (false: unsafe)"
    )
    excess_tau_s: float = Field(10.0, gt=0, description="a link's excess persists over this")
    excess_prior_sigma_m: float = Field(
        0.5, gt=0, description="a link's excess's sigma before any data (then fitted)"
    )
    excess_prior_share: float = Field(
        0.1, gt=0, lt=0.5, description="the share of ranges with their link's excess, a priori"
    )
    excess_prior_weight: float = Field(
        50.0, gt=0, description="ranges the excess's priors are worth"
    )


class EstimatorConfig(Section):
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
    selfcheck: SelfCheckConfig = SelfCheckConfig()
    stillness: StillnessConfig = StillnessConfig()
    nlos: NlosConfig = NlosConfig()
    body: BodyConfig = BodyConfig()
    anchored: AnchoredConfig = AnchoredConfig()

    def without_nlos_mixture(self) -> EstimatorConfig:
        """This configuration with ranges weighed by the Huber kernel (`nlos` off): the batch's
        final solve has its own kernel on all the data, and the decoupled engine's ranges to
        another graph's node are not yet modelled for the mixture."""
        return self.model_copy(update={"nlos": self.nlos.model_copy(update={"enabled": False})})


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, **overrides: Any) -> EstimatorConfig:
    """The defaults, overridden by a YAML file (any subset of fields) and then by `overrides`.

    Anything wrong is one ConfigError line: a file that is not YAML text or not a mapping, an
    unknown key (with the nearest valid one), a value out of its range."""
    data: dict[str, Any] = EstimatorConfig().model_dump(mode="json")
    if path is not None:
        data = _merge(data, read_config_file(path))
    data = _merge(data, overrides)
    try:
        return EstimatorConfig.model_validate(data)
    except ValidationError as err:
        where = f"config {path}" if path is not None else "configuration"
        raise ConfigError(f"{where}: {explain(err, EstimatorConfig)}") from None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The mapping a YAML config file holds (empty for an empty file)."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read config {path}: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"config {path} is not a text file (byte 0x{err.object[err.start]:02x} at offset "
            f"{err.start}): give a YAML file of sections such as `online: {{lag_s: 3}}`"
        ) from None
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or type(err).__name__
        raise ConfigError(f"config {path} is not valid YAML: {problem}{at}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise ConfigError(
            f"config {path} must be a mapping of sections "
            f"({', '.join(EstimatorConfig.model_fields)})"
            f", not a {type(loaded).__name__}"
        )
    return loaded


def explain(err: ValidationError, model: type[BaseModel]) -> str:
    """The first problem of a validation error as one line: where, what, and for an unknown
    key the nearest valid one."""
    first = err.errors()[0]
    loc = [str(part) for part in first["loc"]]
    where = ".".join(loc) or "the configuration"
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    if first["type"] == "extra_forbidden":
        valid = _keys_at(model, loc[:-1])
        near = difflib.get_close_matches(loc[-1], valid, n=1)
        hint = f"did you mean '{near[0]}'?" if near else f"valid keys: {', '.join(valid)}"
        return f"{where}: unknown key; {hint}{more}"
    return f"{where}: {first['msg']} (got {first.get('input')!r}){more}"


def _keys_at(model: type[BaseModel], loc: list[str]) -> list[str]:
    """The field names of the section at `loc` (empty if it is not a section)."""
    for part in loc:
        field = model.model_fields.get(part)
        annotation = field.annotation if field is not None else None
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return []
        model = annotation
    return list(model.model_fields)


def config_yaml(config: EstimatorConfig) -> str:
    """The effective configuration as YAML: what `config.yaml` next to every result holds."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
