"""`fgloc bench badinput`: is bad input detected, reported per node, and kept from the others?
(fgloc issue 24, "Bad input".)

The TrackIO testbed (`fgloc.sim.trackio`, one more hop1 static node than the paper's, `s4`,
to stand in for a node that comes back elsewhere) is simulated once per seed; each case
injects one fault into the log (`fgloc.bench.injections`) or the configuration, and the
online tracker (the joint graph, `harness.track_joint`) runs over it, watched round by round.
Per case:

- reported by: the first status field that names the faulty node (or anchor) after the
  fault began (`self_check`, `checks.NAME`, or a warning naming it), and its delay (s);
- others flagged: self-check events and checks on the other nodes (the clean run's beside);
- others x: the other nodes' median horizontal error from the fault on, over the same run's
  without the fault (1.0: unaffected);
- after: the faulty node's median error once it could have recovered (`recover_s` on), and
  the clean run's over the same span (for a node that came back elsewhere: the stand-in's).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.bench import injections as inj
from fgloc.bench.harness import Col, table, track_joint
from fgloc.core.config import EstimatorConfig
from fgloc.core.records import Estimate, Record, Truth
from fgloc.core.results import NodeStatus, RoundResult
from fgloc.estimator.online import OnlineTracker
from fgloc.eval.metrics import truth_tracks
from fgloc.sim.trackio import UAV_ID, TrackioScenario, simulate_trackio

STAND_IN = "s4"  # the extra hop1 static node: where a relocated node comes back
Inject = Callable[[list[Record], float], list[Record]]  # (log, its t0) -> faulty log
Configure = Callable[[EstimatorConfig], EstimatorConfig]


def _same_log(records: list[Record], t0: float) -> list[Record]:
    return records


def _same_config(config: EstimatorConfig) -> EstimatorConfig:
    return config


@dataclass(frozen=True)
class Case:
    """One fault: which node (or anchor) must be reported, whose error after recovery is
    scored (`victim`), when it begins and when recovery is scored (s from the log's start),
    and how it is injected."""

    name: str
    faulty: str
    victim: str
    start_s: float
    recover_s: float
    inject: Inject = _same_log
    configure: Configure = _same_config
    stand_in: str | None = None  # a relocated node: where it comes back (its truth after)
    detect_from_s: float | None = None  # detection counted from here (default: start_s)


def _motion(node_id: str, q_xy: float, q_z: float) -> Configure:
    def configure(config: EstimatorConfig) -> EstimatorConfig:
        overrides = {**config.motion.overrides, node_id: (q_xy, q_z)}
        motion = config.motion.model_copy(update={"overrides": overrides})
        return config.model_copy(update={"motion": motion})

    return configure


def cases(duration_s: float) -> list[Case]:
    """The faults of issue 24's "Bad input", scaled to a log of `duration_s` (>= 90 s)."""
    a, b = 0.33 * duration_s, 0.75 * duration_s  # a fault's start; a minute's end
    return [
        Case("clean", "", "", 0.0, 0.0),
        Case(
            "motion too tight (w1)",
            "w1",
            "w1",
            0.0,
            0.5 * duration_s,
            configure=_motion("w1", 1e-5, 1e-6),
        ),
        Case(
            "motion too loose (s1)",
            "s1",
            "s1",
            0.0,
            0.5 * duration_s,
            configure=_motion("s1", 10.0, 1.0),
        ),
        Case(
            "anchor 3 m off (beacon1)",
            "beacon1",
            UAV_ID,
            0.0,
            0.5 * duration_s,
            inject=lambda r, t0: inj.shift_anchor(r, "beacon1", (3.0, 0.0, 0.0)),
        ),
        Case(
            "gps jumps 20 m for 5 s",
            UAV_ID,
            UAV_ID,
            a,
            a + 10.0,
            inject=lambda r, t0: inj.jump_fixes(r, UAV_ID, t0 + a, t0 + a + 5.0, (20.0, 0, 0)),
        ),
        Case(
            "link nlos +1.5 m for 60 s (uav-s2)",
            "s2",
            "s2",
            b - 60.0,
            b + 5.0,
            inject=lambda r, t0: inj.link_excess(r, UAV_ID, "s2", t0 + b - 60, t0 + b, 1.5),
        ),
        Case(
            "silent 30 s, back elsewhere (s1)",
            "s1",
            "s1",
            a,
            a + 40.0,
            inject=lambda r, t0: inj.relocate(r, "s1", STAND_IN, t0 + a, t0 + a + 30.0),
            stand_in=STAND_IN,
            detect_from_s=a + 30.0,
        ),
    ]


@dataclass
class Watch:
    """What the tracker reports of the faulty node and of the others, round by round."""

    faulty: str
    from_t: float
    first: dict[str, float] = field(default_factory=dict)  # report -> when it first appeared
    _base: dict[str, int] | None = None
    _base_warnings: set[str] = field(default_factory=set)

    def round(self, tracker: OnlineTracker, result: RoundResult) -> None:
        """Before the fault, what is reported already (the base); from it on, what is new."""
        if not self.faulty:
            return
        st = next((s for s in tracker.status() if s.node_id == self.faulty), None)
        counts = _report_counts(st) if st is not None else {}
        warnings = set(tracker.warnings())
        if result.t < self.from_t:
            self._base, self._base_warnings = counts, warnings
            return
        base = self._base or {}
        for name, n in counts.items():
            if n > base.get(name, 0):
                self.first.setdefault(name, result.t)
        if any(f"'{self.faulty}'" in w for w in warnings - self._base_warnings):
            self.first.setdefault("warning", result.t)


def _report_counts(st: object) -> dict[str, int]:
    """Per status field that reports a fault, how often it has (`self_check`, `checks.X`)."""
    out = {"self_check": int(getattr(st, "self_checks", 0))}
    for name, report in getattr(st, "checks", {}).items():
        out[f"checks.{name}"] = int(report.get("count", 1))
    return out


@dataclass
class Run:
    estimates: list[Estimate]
    truth: list[Truth]
    flagged: dict[str, int]  # node -> self-check events and checks on it
    watch: Watch
    t0: float  # the log's clock at its start
    status: dict[str, NodeStatus]  # at the end


def run_case(
    case: Case, records: list[Record], truth: list[Truth], t0: float, config: EstimatorConfig
) -> Run:
    """The online tracker over the case's log, watched; the truth as the case has it."""
    log = case.inject(records, t0)
    if case.stand_in is not None:
        truth = [
            r
            for r in inj.relocate(
                truth,
                case.faulty,
                case.stand_in,
                t0 + case.start_s,
                t0 + (case.detect_from_s or case.start_s),
            )
            if isinstance(r, Truth)
        ]
    detect_from = case.start_s if case.detect_from_s is None else case.detect_from_s
    watch = Watch(case.faulty, t0 + detect_from)
    estimates, tracker = track_joint(log, case.configure(config), watch.round)
    status = {s.node_id: s for s in tracker.status()}
    flagged = {n: sum(_report_counts(s).values()) for n, s in status.items()}
    return Run(estimates, truth, flagged, watch, t0, status)


def node_errors(
    estimates: Sequence[Estimate],
    truth: Sequence[Truth],
    ids: set[str],
    t_from: float,
    t_to: float = np.inf,
) -> np.ndarray:
    """The horizontal errors (m) of the estimates of `ids` in `[t_from, t_to)`."""
    tracks = truth_tracks(truth)
    errs: list[float] = []
    for node_id in sorted(ids & set(tracks)):
        mine = [e for e in estimates if e.id == node_id and t_from <= e.t < t_to]
        if mine:
            at = tracks[node_id].at(np.array([e.t for e in mine]))
            xy = np.array([e.xyz[:2] for e in mine])
            errs += np.linalg.norm(xy - at[:, :2], axis=1).tolist()
    return np.array(errs)


@dataclass
class Row:
    case: str
    faulty: str
    reported: str | None
    delay_s: float | None
    others_flagged: int
    clean_flagged: int
    others_ratio: float | None
    after_m: float | None
    clean_after_m: float | None


def badinput_bench(
    seeds: Sequence[int],
    duration_s: float,
    config: EstimatorConfig,
    log: Callable[[str], None] = print,
    only: Sequence[str] = (),
) -> list[Row]:
    """Every case on every seed (typical radio); rows in case order, seeds pooled. `only`:
    the cases whose names contain one of these (and the clean run), for a quick look."""
    per_case: dict[str, list[tuple[Case, Run, Run]]] = {}
    for seed in seeds:
        sim = simulate_trackio(TrackioScenario(seed=seed, duration_s=duration_s, n_hop1_static=4))
        t0 = sim.scenario.t0_s
        clean = run_case(cases(duration_s)[0], sim.records, sim.truth, t0, config)
        for case in cases(duration_s):
            if case.name == "clean":
                run = clean
            elif not only or any(o in case.name for o in only):
                run = run_case(case, sim.records, sim.truth, t0, config)
            else:
                continue
            per_case.setdefault(case.name, []).append((case, run, clean))
            log(f"  seed {seed} {case.name}")
    return [_row(runs) for runs in per_case.values()]


def _row(runs: list[tuple[Case, Run, Run]]) -> Row:
    case = runs[0][0]
    spare = {case.faulty, case.victim, case.stand_in or case.faulty, STAND_IN}
    every = {s for _, run, _ in runs for s in run.flagged}
    others = {n for n in every if n not in spare} if case.faulty else every - {STAND_IN}
    reports = [min(w.first, key=w.first.__getitem__) for _, r, _ in runs if (w := r.watch).first]
    delays = [min(r.watch.first.values()) - r.watch.from_t for _, r, _ in runs if r.watch.first]
    ratio, after, clean_after = [], [], []
    for _, run, clean in runs:
        t_start = run.t0 + case.start_s
        bad = node_errors(run.estimates, run.truth, others, t_start)
        good = node_errors(clean.estimates, clean.truth, others, t_start)
        if bad.size and good.size:
            ratio.append(float(np.median(bad) / np.median(good)))
        if case.victim:
            t_rec = run.t0 + case.recover_s
            a = node_errors(run.estimates, run.truth, {case.victim}, t_rec)
            ref = case.stand_in or case.victim
            c = node_errors(clean.estimates, clean.truth, {ref}, t_rec)
            after += [float(np.median(a))] if a.size else []
            clean_after += [float(np.median(c))] if c.size else []
    flagged = sum(run.flagged.get(n, 0) for _, run, _ in runs for n in others)
    clean_flagged = sum(clean.flagged.get(n, 0) for _, _, clean in runs for n in others)
    return Row(
        case.name,
        case.faulty or "-",
        "/".join(sorted(set(reports))) if reports else None,
        float(np.mean(delays)) if delays else None,
        flagged,
        clean_flagged,
        float(np.mean(ratio)) if ratio else None,
        float(np.mean(after)) if after else None,
        float(np.mean(clean_after)) if clean_after else None,
    )


def format_badinput(rows: Sequence[Row], seeds: Sequence[int], duration_s: float) -> str:
    """One row per case."""
    columns = [
        Col("case", 36, align="<"),
        Col("faulty", 8, align="<"),
        Col("reported by", 24, align="<", before=" "),
        Col("delay s", 8, ".1f"),
        Col("others flagged", 15, fmt=str),
        Col("(clean)", 8, fmt=str),
        Col("others x", 9, ".2f"),
        Col("after m", 8, ".2f"),
        Col("(clean)", 8, ".2f"),
    ]
    values = [
        [
            r.case,
            r.faulty,
            r.reported,
            r.delay_s,
            r.others_flagged,
            r.clean_flagged,
            r.others_ratio,
            r.after_m,
            r.clean_after_m,
        ]
        for r in rows
    ]
    title = [f"Bad input on the TrackIO testbed (typical), seeds {list(seeds)}, {duration_s:g} s"]
    notes = [
        "reported by: the first status field naming the faulty node after the fault (a "
        "warning: a new warning naming it); others x: the other nodes' median error against "
        "the clean run's; after: the faulty node's median error once recovered (clean run's)"
    ]
    return table(columns, values, title, notes)
