"""Where the decoupled tracker's graphs live: in this process, or spread over worker
processes, one pipe each. A round is one batch of jobs per phase (the UAVs' graphs, then the
node shards); each job updates one graph and answers what the next phase needs of it. Both
pools run the same `run_job`, so results do not depend on the number of workers."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import WorkerError
from fgloc.core.records import Record
from fgloc.core.results import NodeStatus, RoundResult
from fgloc.estimator.chains import ExternalState
from fgloc.estimator.online import OnlineTracker
from fgloc.estimator.policy import PluginFactory, PolicyFactory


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
    result = graph.update(job.records, now)
    answers = [graph.state_at(n, t) for n, t in job.wanted]
    return GraphOutput(job.index, result, graph.states(), answers)


def new_graph(
    config: EstimatorConfig,
    policy: PolicyFactory,
    grid_offset_s: float,
    plugins: Sequence[PluginFactory] = (),
) -> OnlineTracker:
    graph = OnlineTracker(config, policy, plugins, bodies=False)  # tags are nodes in shards
    graph.backend.grid_offset_s = grid_offset_s
    return graph


def report_of(graph: OnlineTracker) -> GraphReport:
    return GraphReport(graph.counts(), graph.status(), graph.warnings())


class LocalPool:
    """Every graph in this process."""

    def __init__(
        self,
        config: EstimatorConfig,
        policy: PolicyFactory,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        self.config, self.policy, self.plugins = config, policy, plugins
        self.graphs: dict[int, OnlineTracker] = {}

    def create(self, index: int, grid_offset_s: float) -> None:
        self.graphs[index] = new_graph(self.config, self.policy, grid_offset_s, self.plugins)

    def run(self, jobs: list[GraphJob], now: float) -> list[GraphOutput]:
        return [run_job(self.graphs[job.index], job, now) for job in jobs]

    def reports(self) -> dict[int, GraphReport]:
        return {i: report_of(g) for i, g in sorted(self.graphs.items())}

    def anchor_positions(self, index: int) -> dict[str, np.ndarray]:
        return self.graphs[index].anchor_positions()

    def close(self) -> None:
        self.graphs.clear()

    def handle(self, kind: str, payload: Any) -> Any:
        """A worker's request, by kind (see `ProcessPool`)."""
        if kind == "create":
            return self.create(*payload)
        if kind == "run":
            return self.run(*payload)
        if kind == "reports":
            return self.reports()
        return self.anchor_positions(payload)


class Handler(Protocol):
    def handle(self, kind: str, payload: Any) -> Any: ...


class WorkerPipes:
    """Spawned processes, one pipe each, worker i serving the `Handler` that
    `make(*worker_args[i])` builds there (both picklable). A request's answers are all read
    before any failure is raised; a pool that failed once is broken for good."""

    def __init__(self, make: Callable[..., Handler], worker_args: list[tuple[Any, ...]]) -> None:
        context = mp.get_context("spawn")  # a fork would copy this process's GTSAM state
        self._pipes: list[Connection] = []
        self._procs: list[Any] = []
        self._broken: str | None = None
        for args in worker_args:
            ours, theirs = context.Pipe()
            proc = context.Process(target=_serve, args=(theirs, make, args), daemon=True)
            proc.start()
            theirs.close()
            self._pipes.append(ours)
            self._procs.append(proc)

    def __len__(self) -> int:
        return len(self._pipes)

    def alive(self) -> int:
        """How many worker processes are running."""
        return sum(1 for p in self._procs if p.is_alive())

    def ask(self, requests: dict[int, tuple[str, Any]]) -> dict[int, Any]:
        """Send each worker its request, then read every answer before raising for any: a
        worker that failed leaves no answer unread behind it."""
        if self._broken is not None:
            raise WorkerError(f"the workers failed earlier: {self._broken}")
        for w, request in requests.items():
            try:
                self._pipes[w].send(request)
            except (BrokenPipeError, OSError) as err:
                self._broken = f"worker {w} is gone ({err})"
                raise WorkerError(self._broken) from err
        answers, errors = {}, []
        for w in requests:
            try:
                answers[w] = _answer(self._pipes[w])
            except WorkerError as err:
                errors.append(f"worker {w}: {err}")
        if errors:
            self._broken = "; ".join(errors)
            raise WorkerError(self._broken)
        return answers

    def close(self) -> None:
        for pipe, proc in zip(self._pipes, self._procs, strict=True):
            with contextlib.suppress(BrokenPipeError, OSError):  # it died already
                pipe.send(("stop", None))
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._pipes, self._procs = [], []


class ProcessPool:
    """Graphs spread over `workers` processes (graph i on worker i mod workers); a round's
    jobs go out to every worker before any answer is read, so the workers run together."""

    def __init__(
        self,
        config: EstimatorConfig,
        policy: PolicyFactory,
        workers: int,
        plugins: Sequence[PluginFactory] = (),
    ) -> None:
        self._workers = WorkerPipes(LocalPool, [(config, policy, tuple(plugins))] * workers)

    def _ask(self, requests: dict[int, tuple[str, Any]]) -> dict[int, Any]:
        return self._workers.ask(requests)

    def create(self, index: int, grid_offset_s: float) -> None:
        self._ask({index % len(self._workers): ("create", (index, grid_offset_s))})

    def run(self, jobs: list[GraphJob], now: float) -> list[GraphOutput]:
        by_pipe: dict[int, list[GraphJob]] = {}
        for job in jobs:
            by_pipe.setdefault(job.index % len(self._workers), []).append(job)
        answers = self._ask({w: ("run", (batch, now)) for w, batch in by_pipe.items()})
        return sorted((out for a in answers.values() for out in a), key=lambda o: o.index)

    def reports(self) -> dict[int, GraphReport]:
        answers = self._ask({w: ("reports", None) for w in range(len(self._workers))})
        merged: dict[int, GraphReport] = {}
        for a in answers.values():
            merged.update(a)
        return dict(sorted(merged.items()))

    def anchor_positions(self, index: int) -> dict[str, np.ndarray]:
        w = index % len(self._workers)
        positions: dict[str, np.ndarray] = self._ask({w: ("anchors", index)})[w]
        return positions

    def alive(self) -> int:
        return self._workers.alive()

    def close(self) -> None:
        self._workers.close()


def _answer(pipe: Connection) -> Any:
    try:
        kind, payload = pipe.recv()
    except EOFError as err:
        raise WorkerError("a worker process died") from err
    if kind == "error":
        raise WorkerError(payload)
    return payload


def _serve(pipe: Connection, make: Callable[..., Handler], args: tuple[Any, ...]) -> None:
    """A worker's loop: it owns what its handler holds. Ctrl-C is the coordinator's to
    handle (it stops the workers once it has written what it has)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    handler = make(*args)
    while True:
        try:
            kind, payload = pipe.recv()
        except EOFError:  # the coordinator is gone
            return
        if kind == "stop":
            return
        try:
            pipe.send(("ok", handler.handle(kind, payload)))
        except Exception as err:  # the coordinator raises it, typed
            pipe.send(("error", f"{type(err).__name__}: {err}"))
