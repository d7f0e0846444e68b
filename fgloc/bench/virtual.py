"""`fgloc bench virtual`: virtual-anchor registration (Locate3D §3.2, §5.3, Fig. 13, 20b) on
the camera simulator, per noise case and seed: who was visible, which nodes were registered
(correctly or not: a false registration is the one error that must not happen), the share of
visible nodes registered within each window (45 s, the paper's), and the error of the fixes
the registered tracks give, with the share inside their 95 % sphere.

Each window is registered on its own data only (tracks and node trajectories cut to it), as
an online system would after 45 s. The registration takes the case's node sigma as the
estimator's stated error. Its parameters were chosen on seeds 1-3; report on others."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from fgloc.bench.harness import Col, table
from fgloc.core.records import Fix
from fgloc.sim.camera import CameraScenario, CameraSim, simulate_camera
from fgloc.systems.locate3d.virtual import (
    Registration,
    RegistrationParams,
    register_tracks,
    virtual_anchor_fixes,
)

IN95_SCALE = float(np.sqrt(chi2.ppf(0.95, 3)))  # the 95 % sphere's radius, in sigmas
TUNED_ON = "1-3"


@dataclass(frozen=True)
class VirtualCase:
    node_sigma_m: float
    camera_sigma_m: float
    local_frame: bool

    def label(self) -> str:
        frame = "local" if self.local_frame else "world"
        return f"node {self.node_sigma_m:.1f} cam {self.camera_sigma_m:.2f} {frame}"


CASES = tuple(
    VirtualCase(node, cam, local)
    for node in (0.2, 0.4)
    for cam in (0.05, 0.1)
    for local in (False, True)
)


@dataclass(frozen=True)
class VirtualRow:
    case: VirtualCase
    seed: int
    people_visible: int
    nodes_visible: int
    registered: int  # nodes registered in any window
    correct: int  # of those, nodes registered to their own person's track
    false: int  # registrations of a track to a node that is not its person's
    window_visible: int  # node-windows with the node's person in view
    window_registered: int  # node-windows with a correct registration
    fix_error_m: np.ndarray
    fix_in95: float


def virtual_bench(
    seeds: Sequence[int],
    cases: Sequence[VirtualCase] = CASES,
    scenario: CameraScenario | None = None,
    window_s: float = 45.0,
    params: RegistrationParams | None = None,
    log: Callable[[str], None] | None = None,
) -> list[VirtualRow]:
    """One row per case and seed: `scenario` (people, cameras, duration) with the case's
    noise and frame, registered window by window with `params` at the case's node sigma."""
    base, rows = scenario or CameraScenario(), []
    for case in cases:
        tuned = replace(params or RegistrationParams(), node_sigma_m=case.node_sigma_m)
        for seed in seeds:
            sim = simulate_camera(_scenario(base, case, seed))
            rows.append(_row(case, sim, window_s, tuned))
            if log is not None:
                log(f"  {case.label()}, seed {seed}: {rows[-1].false} false")
    return rows


def _scenario(base: CameraScenario, case: VirtualCase, seed: int) -> CameraScenario:
    return replace(
        base,
        seed=seed,
        node_sigma_m=case.node_sigma_m,
        camera_sigma_m=case.camera_sigma_m,
        local_frame=case.local_frame,
    )


@dataclass(frozen=True)
class _Window:
    """One window's outcome: registrations (all, correct), carriers in view, fix errors."""

    registrations: list[Registration]
    correct: list[Registration]
    carriers_in_view: set[str]
    fix_error_m: list[float]
    fix_in95: list[bool]


def _window(sim: CameraSim, t0: float, t1: float, params: RegistrationParams) -> _Window:
    person_of_node = {node: person for person, node in sim.node_of.items()}
    tracks = [r for r in sim.tracks if t0 <= r.t < t1]
    regs = register_tracks(tracks, _cut(sim.nodes, t0, t1), params)
    good = [r for r in regs if _person(sim, r) == person_of_node[r.node]]
    in_view = {sim.person_of[(r.camera, r.track)] for r in tracks} & set(sim.node_of)
    errors, sigmas = _fix_errors(sim, virtual_anchor_fixes(tracks, regs), person_of_node)
    in95 = [e <= IN95_SCALE * s for e, s in zip(errors, sigmas, strict=True)]
    return _Window(regs, good, in_view, errors, in95)


def _row(
    case: VirtualCase, sim: CameraSim, window_s: float, params: RegistrationParams
) -> VirtualRow:
    starts = np.arange(0.0, sim.scenario.duration_s - window_s + 1e-9, window_s)
    windows = [_window(sim, float(t0), float(t0) + window_s, params) for t0 in starts]
    seen = {sim.person_of[(r.camera, r.track)] for r in sim.tracks}
    in95 = [ok for w in windows for ok in w.fix_in95]
    return VirtualRow(
        case,
        sim.scenario.seed,
        len(seen),
        len(seen & set(sim.node_of)),
        len({r.node for w in windows for r in w.registrations}),
        len({r.node for w in windows for r in w.correct}),
        sum(len(w.registrations) - len(w.correct) for w in windows),
        sum(len(w.carriers_in_view) for w in windows),
        sum(len({r.node for r in w.correct}) for w in windows),
        np.array([e for w in windows for e in w.fix_error_m]),
        float(np.mean(in95)) if in95 else float("nan"),
    )


def _person(sim: CameraSim, reg: Registration) -> str:
    return sim.person_of[(reg.camera, reg.track)]


def _cut(
    nodes: dict[str, tuple[np.ndarray, np.ndarray]], t0: float, t1: float
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for node, (t_s, xyz) in nodes.items():
        keep = (t_s >= t0) & (t_s < t1)
        if keep.any():
            out[node] = (t_s[keep], xyz[keep])
    return out


def _fix_errors(
    sim: CameraSim, fixes: list[Fix], person_of_node: dict[str, str]
) -> tuple[list[float], list[float]]:
    """3-D error (m) of each fix against the truth of the node's person, and its sigma."""
    errors, sigmas = [], []
    for f in fixes:
        t_s, xyz = sim.truth[person_of_node[f.id]]
        truth = [np.interp(f.t, t_s, xyz[:, k]) for k in range(3)]
        errors.append(float(np.linalg.norm(np.subtract(f.xyz, truth))))
        sigmas.append(float(np.max(f.sigma)))
    return errors, sigmas


# ---------------------------------------------------------------------------------------------
# the table


def format_virtual(rows: Sequence[VirtualRow], window_s: float = 45.0) -> str:
    columns = [
        Col("case", 26, align="<"),
        Col("seed", 5),
        Col("people", 7),
        Col("nodes", 6),
        Col("reg", 5),
        Col("ok", 4),
        Col("FALSE", 6),
        Col(f"share/{window_s:.0f}s", 10, ".0%"),
        Col("fixes", 7),
        Col("fix p50", 9, ".3f"),
        Col("fix p95", 9, ".3f"),
        Col("in95", 6, ".0%"),
    ]
    lines = []
    for case in dict.fromkeys(r.case for r in rows):
        mine = [r for r in rows if r.case == case]
        lines += [_line(case.label(), str(r.seed), [r]) for r in mine]
        lines.append(_line(case.label(), "all", mine))
    return table(columns, lines)


def _line(label: str, seed: str, rows: Sequence[VirtualRow]) -> list[object]:
    errors = np.concatenate([r.fix_error_m for r in rows])
    visible = sum(r.window_visible for r in rows)
    share = sum(r.window_registered for r in rows) / visible if visible else float("nan")
    in95 = [r.fix_in95 * len(r.fix_error_m) for r in rows if len(r.fix_error_m)]
    p50, p95 = np.percentile(errors, [50, 95]) if len(errors) else (np.nan, np.nan)
    return [
        label,
        seed,
        sum(r.people_visible for r in rows),
        sum(r.nodes_visible for r in rows),
        sum(r.registered for r in rows),
        sum(r.correct for r in rows),
        sum(r.false for r in rows),
        share,
        len(errors),
        p50,
        p95,
        sum(in95) / len(errors) if len(errors) else float("nan"),
    ]
