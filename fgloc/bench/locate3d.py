"""`fgloc bench locate3d`: Locate3D's scenarios from no prior layout, per seed and noise
profile, each measured by several methods side by side:

- plan: the edge plan (minimum spanning tree by w = π r² f_θ σ_los, critical links for
  rigidity, loop links with what the budget of 1.5 links a node leaves);
- tree: the spanning tree alone;
- random: a random spanning tree, completed like the plan (critical and loop links);
- range-2n, range-3n: range-only baselines with 2n - 3 and 3n - 4 links (the shortest);
- all: every feasible link, with angles;
- update (with plan): the nodes moved up to 1 m, the planned links measured again and
  solved from the plan's solution;
- blind: the candidates without `angle_ok` (before measuring, nobody knows whom a node's
  antenna faces), planned in one go as before issue 27;
- rounds: the same candidates planned in two rounds (`rounds.py`): the first round's tree
  measured, the second planned on the headings it gave, both measured and solved
  ("round 1" is the first alone).

For each: 3-D position error, heading error of the nodes that measured angles, the links
measured, how many nodes the links determine, NEES of the plan's covariances, and the wall
time per stage: read (the log parsed back from a file), plan, initialize, solve. The small
room measures every pair every second while three nodes walk: it is solved epoch by epoch
(`solve_epochs`), with angles (all) and without (range-only). Where a plan is measured, the
spanning tree's weight is also ranked among random spanning trees of the same candidates.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from fgloc.bench.harness import Col, grid, table
from fgloc.bench.plan_rounds import rounds_records
from fgloc.core.records import Candidate, Estimate, Peer, Record
from fgloc.io.logformat import read_log, write_log
from fgloc.sim.locate3d import (
    ROUGH_RANGE_SPREAD,
    NetworkScenario,
    network_scenario,
    small_scenario,
)
from fgloc.systems.locate3d.network import NetworkResult, range_only, solve_epochs, solve_network
from fgloc.systems.locate3d.plan import ANCHORS_VERTEX, EdgePlan, link_weight, plan_edges

METHODS = ("plan", "tree", "random", "range-2n", "range-3n", "all", "blind", "rounds")
ROWS = (*METHODS[:1], "update", *METHODS[1:-1], "round 1", "rounds")  # plan, then its update
SMALL_METHODS = ("all", "range-only")
TUNED_ON = "seeds 1-3, profile typical"
RANDOM_TREES = 100


@dataclass
class Locate3dRow:
    scenario: str
    seed: int
    profile: str
    method: str
    position_m: np.ndarray
    heading_deg: np.ndarray
    orientation_deg: np.ndarray  # the whole rotation's error (roll and pitch too)
    links: int
    with_angles: int  # peer records with angles
    determined: int
    nodes: int
    nees: float | None  # mean
    nees_median: float | None
    seconds: dict[str, float] = field(default_factory=dict)
    tree_rank: float | None = None  # share of random trees lighter than the plan's


def locate3d_bench(
    scenario: str,
    seeds: Sequence[int],
    profiles: Sequence[str] = ("typical",),
    methods: Sequence[str] = METHODS,
    anchors: int | None = None,
    rough_spread: float = ROUGH_RANGE_SPREAD,
) -> list[Locate3dRow]:
    if scenario == "small":
        small = [m for m in methods if m in SMALL_METHODS]
        cells = grid(
            profiles, seeds, small, lambda p, seed: (seed, p), lambda m, s: [_small(*s, m)]
        )
        return [row for cell in cells for row in cell.result]

    def simulate(profile: str, seed: int) -> tuple[NetworkScenario, list[Candidate]]:
        sc = network_scenario(scenario, seed, profile, anchors, rough_spread)
        return sc, sc.candidates()

    def run(method: str, sim: tuple[NetworkScenario, list[Candidate]]) -> list[Locate3dRow]:
        return _network(scenario, *sim, method)

    return [row for cell in grid(profiles, seeds, methods, simulate, run) for row in cell.result]


def _small(seed: int, profile: str, method: str) -> Locate3dRow:
    sim = small_scenario(seed, profile=profile, epochs=10)
    records = sim.records if method == "all" else [_range_only(r) for r in sim.records]
    seconds: dict[str, float] = {"read": read_seconds(records), "plan": 0.0}
    results = solve_epochs(records)
    poses = {s.t: s.poses for s in sim.epochs}
    scores = _Scores()
    for result in results:
        for stage, s in result.seconds.items():
            seconds[stage] = seconds.get(stage, 0.0) + s
        for est in result.estimates:
            scores.add(est, result.poses[est.id], poses[est.t][est.id], est.cov is not None)
    peers = [r for r in records if isinstance(r, Peer)]
    return Locate3dRow(
        "small",
        seed,
        profile,
        method,
        *scores.errors(),
        len(peers) // 2,
        sum(1 for p in peers if p.azimuth is not None),
        sum(sum(e.extra["determined"] for e in r.estimates) for r in results),
        sum(len(r.estimates) for r in results),
        *scores.nees(),
        seconds,
    )


def _network(
    scenario: str, sc: NetworkScenario, candidates: list[Candidate], method: str
) -> list[Locate3dRow]:
    if method in ("blind", "rounds"):
        return [
            _solved(scenario, sc, name, records, plan_s)
            for name, records, plan_s in rounds_records(sc, candidates, method)
        ]
    start = time.perf_counter()
    plan, links = _links(sc, candidates, method)
    plan_s = time.perf_counter() - start
    records = sc.records(links)
    if method.startswith("range"):
        records = [_range_only(r) for r in records]
    read_s = read_seconds(records)
    result = solve_network(records, covariances=None if method == "plan" else False)
    row = score_row(scenario, sc, method, records, result)
    row.seconds = {"read": read_s, "plan": plan_s, **result.seconds}
    if method != "plan" or plan is None:
        return [row]
    row.tree_rank = _tree_rank(plan, candidates, sc.anchors, sc.seed)
    return [row, _update(scenario, sc, links, result)]


def _solved(
    scenario: str, sc: NetworkScenario, method: str, records: list[Record], plan_s: float
) -> Locate3dRow:
    result = solve_network(records, covariances=None if method == "rounds" else False)
    row = score_row(scenario, sc, method, records, result)
    row.seconds = {"read": read_seconds(records), "plan": plan_s, **result.seconds}
    return row


UPDATE_STEP_M = 1.0  # how far nodes move between the plan's solve and its update


def _update(
    scenario: str, sc: NetworkScenario, links: list[tuple[str, str]], last: NetworkResult
) -> Locate3dRow:
    """The nodes a second later, up to `UPDATE_STEP_M` away: the planned links measured
    again and solved from the last solution."""
    moved = sc.moved(UPDATE_STEP_M)
    records = moved.records(links)
    result = solve_network(records, previous=last.poses)
    row = score_row(scenario, moved, "update", records, result)
    row.seconds = {"read": read_seconds(records), "plan": 0.0, **result.seconds}
    return row


def _links(
    sc: NetworkScenario, candidates: list[Candidate], method: str
) -> tuple[EdgePlan | None, list[tuple[str, str]]]:
    n = len(sc.names)
    if method in ("plan", "tree"):
        plan = plan_edges(candidates, sc.anchors, rigid=method == "plan")
        return plan, [(m.a, m.b) for m in plan.measures]
    if method == "random":
        plan = plan_edges(candidates, sc.anchors, tree_rng=np.random.default_rng([sc.seed, 7]))
        return plan, [(m.a, m.b) for m in plan.measures]
    if method in ("range-2n", "range-3n"):
        count = 2 * n - 3 if method == "range-2n" else 3 * n - 4
        return None, _shortest_spread(candidates, count, n)
    if method == "all":
        return None, [(c.a, c.b) for c in candidates]
    raise ValueError(f"unknown method '{method}': use {', '.join(METHODS)}")


def _shortest_spread(candidates: list[Candidate], count: int, n: int) -> list[tuple[str, str]]:
    """`count` short links spread over the nodes: by rough range, a link is taken while one
    of its ends has fewer than its share (2 count / n, rounded up) of links."""
    share = int(np.ceil(2 * count / n))
    degree: dict[str, int] = {}
    out: list[tuple[str, str]] = []
    for c in sorted(candidates, key=lambda c: c.range_est or 0.0):
        if len(out) >= count:
            break
        if min(degree.get(c.a, 0), degree.get(c.b, 0)) < share:
            out.append((c.a, c.b))
            degree[c.a] = degree.get(c.a, 0) + 1
            degree[c.b] = degree.get(c.b, 0) + 1
    return out


def score_row(
    scenario: str,
    sc: NetworkScenario,
    method: str,
    records: list[Record],
    result: NetworkResult,
) -> Locate3dRow:
    truth = sc.poses
    scores = _Scores()
    for est in result.estimates:
        with_cov = est.cov is not None and bool(est.extra["determined"])
        scores.add(est, result.poses[est.id], truth[est.id], with_cov)
    peers = [r for r in records if isinstance(r, Peer)]
    return Locate3dRow(
        scenario,
        sc.seed,
        sc.profile.name,
        method,
        *scores.errors(),
        len(peers) // 2,
        sum(1 for p in peers if p.azimuth is not None),
        sum(1 for e in result.estimates if e.extra["determined"]),
        len(result.estimates),
        *scores.nees(),
    )


class _Scores:
    """Errors of a run's estimates against the truth: position, heading and whole rotation
    (nodes with a heading), NEES (those `add` is told to use the covariance of)."""

    def __init__(self) -> None:
        self.position: list[float] = []
        self.heading: list[float] = []
        self.whole: list[float] = []
        self.nees_values: list[float] = []

    def add(self, est: Estimate, solved: gtsam.Pose3, truth: gtsam.Pose3, with_cov: bool) -> None:
        diff = np.subtract(est.xyz, truth.translation())
        self.position.append(float(np.linalg.norm(diff)))
        if est.rpy is not None:
            self.heading.append(_heading_deg(solved, truth))
            self.whole.append(_rotation_deg(solved, truth))
        if with_cov and est.cov is not None:
            self.nees_values.append(float(diff @ np.linalg.solve(np.array(est.cov), diff)))

    def errors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.position), np.array(self.heading), np.array(self.whole)

    def nees(self) -> tuple[float | None, float | None]:
        if not self.nees_values:
            return None, None
        return float(np.mean(self.nees_values)), float(np.median(self.nees_values))


def _heading_deg(solved: gtsam.Pose3, truth: gtsam.Pose3) -> float:
    turn = solved.rotation().yaw() - truth.rotation().yaw()
    return float(np.rad2deg(abs(np.angle(np.exp(1j * turn)))))


def _rotation_deg(solved: gtsam.Pose3, truth: gtsam.Pose3) -> float:
    turn = gtsam.Rot3.Logmap(truth.rotation().between(solved.rotation()))
    return float(np.rad2deg(np.linalg.norm(turn)))


def _range_only(r: Record) -> Record:
    return range_only(r) if isinstance(r, Peer) else r


def read_seconds(records: list[Record]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.jsonl"
        write_log(path, records)
        start = time.perf_counter()
        read_log(path)
        return time.perf_counter() - start


def _tree_rank(
    plan: EdgePlan, candidates: list[Candidate], anchors: Sequence[str], seed: int
) -> float:
    """The share of `RANDOM_TREES` random spanning trees of the candidates lighter (by the
    paper's weight) than the plan's tree."""
    anchor_set = set(anchors)
    vertex = lambda n: ANCHORS_VERTEX if n in anchor_set else n  # noqa: E731
    kept = [c for c in candidates if vertex(c.a) != vertex(c.b)]
    names = sorted({vertex(n) for c in kept for n in (c.a, c.b)})
    index = {n: i for i, n in enumerate(names)}
    rows = np.array([index[vertex(c.a)] for c in kept])
    cols = np.array([index[vertex(c.b)] for c in kept])
    cost = np.array([link_weight(c.range_est or 0.0, c.angle_ok, c.los) for c in kept])
    rng = np.random.default_rng([seed, 8])
    lighter = 0
    trees = _random_trees(len(kept))
    for _ in range(trees):
        shape = (len(names), len(names))
        random = coo_matrix((rng.random(len(kept)) + 1e-9, (rows, cols)), shape=shape).tocsr()
        tree = minimum_spanning_tree(random).tocoo()
        chosen = {(int(i), int(j)) for i, j in zip(tree.row, tree.col, strict=True)}
        weight = sum(
            w
            for r, c, w in zip(rows, cols, cost, strict=True)
            if (int(r), int(c)) in chosen or (int(c), int(r)) in chosen
        )
        lighter += weight < plan.weight
    return lighter / trees


def _random_trees(candidates: int) -> int:
    """`RANDOM_TREES`, or fewer where the candidates are many (the city's 1.2 million)."""
    return RANDOM_TREES if candidates <= 100_000 else RANDOM_TREES // 5


_COLUMNS = (
    Col("scenario", 8, align="<"),
    Col("profile", 9, align="<"),
    Col("method", 10, align="<"),
    Col("seeds", 6),
    Col("pos med", 9, ".3f"),
    Col("pos p90", 9, ".3f"),
    Col("head med", 9, ".2f"),
    Col("rot med", 8, ".2f"),
    Col("links", 8, ".0f"),
    Col("/node", 7, ".2f"),
    Col("angles", 8, ".0f"),
    Col("determ", 8, ".1%"),
    Col("NEES", 7, ".2f"),
    Col("NEESmd", 7, ".2f"),
    Col("read s", 8, ".2f"),
    Col("plan s", 8, ".2f"),
    Col("init s", 8, ".2f"),
    Col("solve s", 8, ".2f"),
)


def format_locate3d(rows: list[Locate3dRow]) -> str:
    title = (
        "Locate3D from no prior layout: 3-D position error (m), heading and whole-rotation "
        "error (deg) of nodes that measured angles, links measured (per node), peer records "
        "with angles, "
        "share of nodes determined, NEES mean and median (3 and 2.37 expected), "
        "wall time per stage (mean per seed) "
        f"[tuned on {TUNED_ON}]"
    )
    keys = sorted({(r.scenario, r.profile, r.method) for r in rows}, key=_order)
    lines = [
        _line(*key, [r for r in rows if (r.scenario, r.profile, r.method) == key]) for key in keys
    ]
    ranks = [r.tree_rank for r in rows if r.tree_rank is not None]
    notes = []
    if ranks:
        notes.append(
            f"the plan's spanning tree is lighter than {100 * (1 - max(ranks)):.0f} % or more "
            f"of the random spanning trees ({RANDOM_TREES}, 20 above 100,000 candidates) in "
            "every seed"
        )
    return table(_COLUMNS, lines, title=[title], notes=notes)


def _order(key: tuple[str, str, str]) -> tuple[int, str, int]:
    methods = list(ROWS) + list(SMALL_METHODS)
    scenarios = ["small", "medium", "city"]
    s = scenarios.index(key[0]) if key[0] in scenarios else 9
    return (s, key[1], methods.index(key[2]) if key[2] in methods else 99)


def _line(scenario: str, profile: str, method: str, group: list[Locate3dRow]) -> list[object]:
    pos = np.concatenate([r.position_m for r in group])
    head = np.concatenate([r.heading_deg for r in group])
    rot = np.concatenate([r.orientation_deg for r in group])
    nodes = sum(r.nodes for r in group)
    nees = [r.nees for r in group if r.nees is not None]
    medians = [r.nees_median for r in group if r.nees_median is not None]
    stage = lambda k: np.mean([r.seconds.get(k, 0.0) for r in group])  # noqa: E731
    return [
        scenario,
        profile,
        method,
        len(group),
        np.median(pos),
        np.percentile(pos, 90),
        np.median(head) if len(head) else float("nan"),
        np.median(rot) if len(rot) else float("nan"),
        np.mean([r.links for r in group]),
        np.mean([r.links / max(r.nodes + 1, 1) for r in group]),
        np.mean([r.with_angles for r in group]),
        sum(r.determined for r in group) / max(nodes, 1),
        np.mean(nees) if nees else float("nan"),
        np.median(medians) if medians else float("nan"),
        stage("read"),
        stage("plan"),
        stage("initialize"),
        stage("solve") + stage("covariances"),
    ]
