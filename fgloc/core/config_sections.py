"""Sections of the estimators' configuration (`fgloc.core.config`), the base of them all and
the ones config.py has no room for: the self-check, stillness and rigid bodies."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Section(BaseModel):
    """A part of the configuration: an unknown key (a typo, `lag_sec` for `lag_s`) is an
    error, never silently ignored; so is an infinite or NaN number."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SelfCheckConfig(Section):
    """The online tracker's self-check (`fgloc.estimator.selfcheck`): each node's range
    innovations over a window, whitened by their own sigma, on their NLOS-free side (NLOS
    only lengthens a range, so a range shorter than predicted is what a wrong state shows);
    a node whose statistic passes `level` is re-entered from its recent ranges."""

    enabled: bool = Field(True, description="watch every node's innovations")
    window_s: float = Field(10.0, gt=0, description="the innovations a test looks back over")
    level: float = Field(
        6.0, gt=0, description="chi-square per degree of freedom (1 when consistent) that fails"
    )
    clip: float = Field(5.0, gt=0, description="a whitened innovation counts at most this much")
    min_ranges: int = Field(20, ge=1, description="fewer in the window: no test")
    settle_s: float = Field(10.0, ge=0, description="no test this long after a node (re-)enters")
    q_scale: float = Field(
        4.0, ge=1, description="a re-entered node's motion noise is multiplied by this"
    )


class StillnessConfig(Section):
    """Whether each indoor node is standing still, decided on its ranges
    (`fgloc.estimator.stillness`): over `window_s` a static and a constant-velocity fit
    (`init.moving_delta_cost` apart, as at entry); a still node's keyframes carry a
    zero-velocity prior of `sigma_v_mps` and its motion noise is the still one."""

    enabled: bool = Field(False, description="decide still/moving per node from its ranges")
    window_s: float = Field(8.0, gt=0, description="the ranges a decision looks back over")
    every_s: float = Field(2.0, gt=0, description="how often a node's decision is taken again")
    min_ranges: int = Field(12, ge=4, description="fewer in the window: taken as moving")
    sigma_v_mps: float = Field(0.02, gt=0, description="velocity prior of a still keyframe")


class BodyConfig(Section):
    """Rigid bodies with several tags (`body` records), solved by the smoother as one planar
    pose each (`fgloc.estimator.bodies`)."""

    step_s: float = Field(
        0.01, gt=0, description="one pose per this much time at most; a range takes the nearest"
    )
    q_xy: float = Field(
        0.5,
        gt=0,
        description="the pose's random walk between poses, m/sqrt(s) (a starting "
        "value: its scale is fitted to the residuals)",
    )
    q_yaw: float = Field(1.0, gt=0, description="... and of its heading, rad/sqrt(s)")
    calibrate: bool = Field(
        True, description="a range bias per anchor, per tag and per link, in the graph"
    )
    bias_sigma_m: float = Field(
        0.3,
        gt=0,
        description="prior sigma of an anchor's and of a tag's range bias (antenna "
        "delay: tens of cm at most)",
    )
    chunk_s: float = Field(
        300.0,
        ge=0,
        description="the smoother solves a body in spans this long (0: whole): "
        "its memory and time grow faster than the log's length",
    )
    overlap_s: float = Field(10.0, ge=0, description="data a span reads beyond its ends (s)")
    link_sigma_m: float = Field(
        0.05,
        gt=0,
        description="prior sigma of a link's bias beyond its anchor's and its "
        "tag's (a starting value: its scale is fitted)",
    )


class AnchoredConfig(Section):
    """Nodes that range fixed anchors only (no UAV, no peers, no odometry), smoothed whole
    as a chain of positions with their ranges' biases and the mirror through the anchors'
    plane as unknowns (`fgloc.estimator.anchored`)."""

    enabled: bool = Field(
        True, description="smooth such nodes so (false: as the other nodes, round by round)"
    )
    step_s: float = Field(
        0.1, gt=0, description="one position per this much time at most; a range takes its own"
    )
    q_acc: float = Field(
        1.0,
        gt=0,
        description="white acceleration between positions, m/s^1.5 (a starting value: its "
        "scale is fitted to the residuals)",
    )
    q_walk_m: float = Field(
        3.0, gt=0, description="a weak random walk of the position besides, m/sqrt(s) (fixed)"
    )
    calibrate: bool = Field(
        True, description="a range bias per anchor, per node and per link, in the graph"
    )
    bias_sigma_m: float = Field(
        0.3,
        gt=0,
        description="prior sigma of an anchor's and of a node's range bias (antenna delay: "
        "tens of cm at most)",
    )
    link_sigma_m: float = Field(
        0.05,
        gt=0,
        description="prior sigma of a link's bias beyond its anchor's and its node's (a "
        "starting value: its scale is fitted)",
    )
    nlos: bool = Field(
        True,
        description="ranges weighed by the NLOS mixture (`nlos`'s priors), fitted to the "
        "residuals; false: a Huber kernel",
    )
    bound_sigma_m: float = Field(
        0.001, gt=0, description="how hard a region's height bound holds a position at it"
    )
    chunk_s: float = Field(
        300.0, ge=0, description="solved in spans this long (0: whole), as bodies are"
    )
    overlap_s: float = Field(10.0, ge=0, description="data a span reads beyond its ends (s)")
