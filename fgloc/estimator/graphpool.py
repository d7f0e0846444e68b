"""Where the decoupled tracker's graphs live: in this process, or spread over worker
processes, one pipe each. A round is one batch of jobs per phase (the UAVs' graphs, then the
node shards); each job updates one graph and answers what the next phase needs of it. Both
pools run the same `run_job`, so results do not depend on the number of workers."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from fgloc.config import EstimatorConfig
from fgloc.estimator.graph import ExternalState
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.policy import PolicyFactory
from fgloc.measurements import Record
from fgloc.results import NodeStatus, RoundResult


@dataclass
class GraphJob:
    """One graph's part of a round: states of other graphs' nodes its records name, the
    records, the persistent error its nodes inherit (None: unchanged), and the (node, time)
    pairs whose states other graphs will want after the update."""

    index: int
    records: list[Record]
    externals: list[ExternalState] = field(default_factory=list)
    persistent_cov: np.ndarray | None = None
    wanted: list[tuple[str, float]] = field(default_factory=list)


@dataclass
class GraphOutput:
    index: int
    result: RoundResult
    states: dict[str, ExternalState]  # every tracked node with a marginal, at its newest
    answers: list[ExternalState | None]  # `wanted`, in order


@dataclass
class GraphReport:
    counts: dict[str, int]
    status: list[NodeStatus]
    warnings: list[str]


def run_job(graph: OnlineTracker, job: GraphJob, now: float) -> GraphOutput:
    for state in job.externals:
        graph.builder.externals.put(state.node_id, state)
    graph.builder.externals.prune(now)
    if job.persistent_cov is not None:
        graph.persistent_cov = job.persistent_cov
    result = graph.update(job.records, now if np.isfinite(now) else None)
    answers = [graph.state_at(n, t) for n, t in job.wanted]
    return GraphOutput(job.index, result, graph.states(), answers)


def new_graph(
    config: EstimatorConfig, policy: PolicyFactory, grid_offset_s: float
) -> OnlineTracker:
    graph = OnlineTracker(config, policy)
    graph.backend.grid_offset_s = grid_offset_s
    return graph


def report_of(graph: OnlineTracker) -> GraphReport:
    return GraphReport(graph.counts(), graph.status(), graph.warnings())


class LocalPool:
    """Every graph in this process."""

    def __init__(self, config: EstimatorConfig, policy: PolicyFactory) -> None:
        self.config, self.policy = config, policy
        self.graphs: dict[int, OnlineTracker] = {}

    def create(self, index: int, grid_offset_s: float) -> None:
        self.graphs[index] = new_graph(self.config, self.policy, grid_offset_s)

    def run(self, jobs: list[GraphJob], now: float) -> list[GraphOutput]:
        return [run_job(self.graphs[job.index], job, now) for job in jobs]

    def reports(self) -> dict[int, GraphReport]:
        return {i: report_of(g) for i, g in sorted(self.graphs.items())}

    def anchor_positions(self, index: int) -> dict[str, np.ndarray]:
        return self.graphs[index].anchor_positions()

    def close(self) -> None:
        self.graphs.clear()


class ProcessPool:
    """Graphs spread over `workers` processes (graph i on worker i mod workers); a round's
    jobs go out to every worker before any answer is read, so the workers run together."""

    def __init__(self, config: EstimatorConfig, policy: PolicyFactory, workers: int) -> None:
        context = mp.get_context("spawn")  # a fork would copy this process's GTSAM state
        self._pipes: list[Connection] = []
        self._procs: list[Any] = []
        for _ in range(workers):
            ours, theirs = context.Pipe()
            proc = context.Process(target=_serve, args=(theirs, config, policy), daemon=True)
            proc.start()
            theirs.close()
            self._pipes.append(ours)
            self._procs.append(proc)

    def _pipe(self, index: int) -> Connection:
        return self._pipes[index % len(self._pipes)]

    def create(self, index: int, grid_offset_s: float) -> None:
        self._pipe(index).send(("create", (index, grid_offset_s)))

    def run(self, jobs: list[GraphJob], now: float) -> list[GraphOutput]:
        by_pipe: dict[int, list[GraphJob]] = {}
        for job in jobs:
            by_pipe.setdefault(job.index % len(self._pipes), []).append(job)
        for w, batch in by_pipe.items():
            self._pipes[w].send(("run", (batch, now)))
        outputs = [out for w in by_pipe for out in _answer(self._pipes[w])]
        return sorted(outputs, key=lambda o: o.index)

    def reports(self) -> dict[int, GraphReport]:
        for pipe in self._pipes:
            pipe.send(("reports", None))
        merged: dict[int, GraphReport] = {}
        for pipe in self._pipes:
            merged.update(_answer(pipe))
        return dict(sorted(merged.items()))

    def anchor_positions(self, index: int) -> dict[str, np.ndarray]:
        pipe = self._pipe(index)
        pipe.send(("anchors", index))
        return _answer(pipe)

    def close(self) -> None:
        for pipe, proc in zip(self._pipes, self._procs, strict=True):
            with contextlib.suppress(BrokenPipeError, OSError):  # it died already
                pipe.send(("stop", None))
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._pipes, self._procs = [], []


class WorkerError(RuntimeError):
    """A graph worker process failed; its message says how."""


def _answer(pipe: Connection) -> Any:
    try:
        kind, payload = pipe.recv()
    except EOFError as err:
        raise WorkerError("a graph worker process died") from err
    if kind == "error":
        raise WorkerError(payload)
    return payload


def _serve(pipe: Connection, config: EstimatorConfig, policy: PolicyFactory) -> None:
    """A worker's loop: it owns the graphs created on it."""
    pool = LocalPool(config, policy)
    while True:
        kind, payload = pipe.recv()
        if kind == "stop":
            return
        try:
            if kind == "create":
                pool.create(*payload)
                continue
            if kind == "run":
                out: Any = pool.run(*payload)
            elif kind == "reports":
                out = pool.reports()
            else:
                out = pool.anchor_positions(payload)
            pipe.send(("ok", out))
        except Exception as err:  # the coordinator raises it, typed
            pipe.send(("error", f"{type(err).__name__}: {err}"))
