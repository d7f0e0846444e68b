"""Smoothing many logs: each log one task, on this machine one after the other (`local`) or as
Ray tasks (`ray`: a local Ray instance by default, an existing cluster at `address`). Every
log gets `OUT/<log name>/` as one log gets `OUT/` (its estimates, TUM files and status.json),
and a status of its own: a bad log is reported and the others finish. A task whose worker
process dies is run again (up to `RETRIES` times) and reported if it never finishes.

Ray is the optional extra `fgloc[distributed]`; the local engine needs nothing more.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from fgloc.config import EstimatorConfig
from fgloc.errors import ConfigError, Interrupted, WorkerError
from fgloc.estimator.chunked import ChunkMap, ChunkOutput, smooth_chunk
from fgloc.io.folder import OutputFolder
from fgloc.io.names import RUNS_NAME, Product, folder_name
from fgloc.io.outputs import write_text_atomic
from fgloc.logformat import ReadReport
from fgloc.measurements import Record
from fgloc.progress import progress_bar as tqdm  # a bar on a terminal only

Engine = Literal["local", "ray"]
RETRIES = 2  # runs of a task again after its worker process died


@dataclass
class LogStatus:
    """How one log's smoothing ended: `finished`, or `failed: <why>`."""

    log: str
    out_dir: str
    state: str
    rounds: int = 0
    estimates: int = 0
    bad_records: int = 0
    wall_s: float = 0.0


def out_dirs(logs: Sequence[Path], out: Path) -> list[Path]:
    """`OUT/<log name>/` per log (the name without .jsonl / .gz); a name that repeats gets
    its parent directory's name in front, then a number. Each is one folder strictly inside
    `OUT`, never one of fgloc's own names there, one per log (`fgloc.io.names.folder_name`;
    letter case ignored, for case-insensitive file systems)."""
    taken: set[str] = set()
    dirs = []
    for log in logs:
        name = log.name.removesuffix(".gz").removesuffix(".jsonl") or "log"
        numbered = (f"{name}-{i}" for i in itertools.count(2))
        for candidate in itertools.chain((name, f"{log.parent.name}-{name}"), numbered):
            folder = folder_name(candidate)
            if folder.lower() not in taken:
                taken.add(folder.lower())
                dirs.append(out / folder)
                break
    return dirs


def smooth_log(log: str, out_dir: str, config: dict[str, Any], strict: bool) -> LogStatus:
    """One log smoothed into `out_dir` (the task each engine runs): never raises for a bad
    log, it says so in the status it returns (and in `out_dir/status.json`)."""
    from fgloc.pipeline import read_records, run_batch

    start = time.perf_counter()
    report: ReadReport | None = None
    try:
        cfg = EstimatorConfig.model_validate(config)
        records, report = read_records(log, strict=strict)
        summary = run_batch(records, cfg, report, Path(out_dir), progress=False)
    except Interrupted:
        raise  # a stop on request stops every log
    except Exception as err:  # one log's failure, whatever it is, must not stop the others
        reason = f"failed: {type(err).__name__}: {err}"
        bad = report.bad if report is not None else 0
        return LogStatus(log, out_dir, reason, bad_records=bad, wall_s=time.perf_counter() - start)
    return LogStatus(
        log,
        out_dir,
        summary.state,
        summary.rounds,
        summary.n_estimates,
        report.bad,
        time.perf_counter() - start,
    )


Task = Callable[[str, str, dict[str, Any], bool], LogStatus]


def smooth_logs(
    logs: Sequence[Path],
    out: Path,
    config: EstimatorConfig,
    engine: Engine = "local",
    address: str | None = None,
    strict: bool = False,
    progress: bool = True,
    task: Task = smooth_log,
) -> list[LogStatus]:
    """Every log smoothed into its own directory under `out`; the statuses in the logs'
    order, also written to `out/runs.json`. `out` is held for the whole run, checked and
    cleared of fgloc's earlier per-log folders first (`fgloc.io.folder`)."""
    # absolute paths: a Ray task runs in another working directory (on a cluster, the logs
    # and `out` must be on a file system every node shares)
    dirs = out_dirs(logs, out.resolve())
    folder = _claim(out, dirs, logs)
    jobs = [
        (str(log.resolve()), str(d), config.model_dump(mode="json"), strict)
        for log, d in zip(logs, dirs, strict=True)
    ]
    statuses: list[LogStatus] = [LogStatus(j[0], j[1], "not run") for j in jobs]
    try:
        with tqdm(total=len(jobs), unit="log", disable=not progress, leave=False) as bar:
            if engine == "ray":
                cpus = max(1, config.batch.workers)  # a chunked log's processes
                _on_ray(jobs, address, task, cpus, statuses, bar.update)
            else:
                for i, job in enumerate(jobs):
                    statuses[i] = task(*job)
                    bar.update(1)
    finally:  # interrupted too: what finished is said
        document = {"engine": engine, "logs": [asdict(s) for s in statuses]}
        try:
            write_text_atomic(out / RUNS_NAME, json.dumps(document, indent=2) + "\n")
        finally:
            folder.close()
    return statuses


def _claim(out: Path, dirs: list[Path], logs: Sequence[Path]) -> OutputFolder:
    """`out` held, checked, fgloc's earlier `runs.json` and log folders removed, the new
    ones listed."""
    folder = OutputFolder(out)
    folder.open([Product("runs", (RUNS_NAME, *(d.name for d in dirs)))], logs)
    try:
        for name in (*(d.name for d in dirs), RUNS_NAME):
            folder.add(name, "runs")
    except BaseException:
        folder.close()
        raise
    return folder


def _on_ray(
    jobs: list[tuple[str, str, dict[str, Any], bool]],
    address: str | None,
    task: Task,
    cpus: int,
    statuses: list[LogStatus],
    advance: Callable[[int], object],
) -> None:
    """Fill `statuses` as the tasks end, in any order."""
    with _ray_session(address) as ray:
        remote = ray.remote(max_retries=RETRIES, retry_exceptions=False, num_cpus=cpus)(task)
        refs = [remote.remote(*job) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                statuses[i] = _collect(ray, ref, jobs[i])
                advance(1)


@contextmanager
def _ray_session(address: str | None) -> Iterator[Any]:
    """Ray, connected to the cluster at `address` or to a local instance it starts (and
    stops again); an instance already connected is used as it is."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here and address:
        ray.init(address=address, log_to_driver=False)
    elif started_here:
        ray.init(include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def _collect(ray: Any, ref: Any, job: tuple[str, str, dict[str, Any], bool]) -> LogStatus:
    """A task's status; a task that failed in Ray itself (its worker died more often than
    it was retried, or it raised) is reported as failed, never lost."""
    try:
        status: LogStatus = ray.get(ref)
        return status
    except ray.exceptions.RayError as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return LogStatus(job[0], job[1], f"failed: {type(err).__name__}: {reason}")


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ConfigError("the ray engine needs Ray: pip install 'fgloc[distributed]'") from err
    return ray


@contextmanager
def ray_chunk_map(address: str | None) -> Iterator[ChunkMap]:
    """A chunk map (`ChunkedSmoother`) that runs one long log's chunks as Ray tasks (a task
    whose worker dies is run again, up to `RETRIES` times; one that still fails fails the
    log, as a typed `WorkerError`)."""
    with _ray_session(address) as ray:
        remote = ray.remote(max_retries=RETRIES)(smooth_chunk)

        def run(
            fn: object, chunks: Iterable[list[Record]], configs: Iterable[EstimatorConfig]
        ) -> Iterator[ChunkOutput]:
            refs = [remote.remote(c, cfg) for c, cfg in zip(chunks, configs, strict=False)]
            for ref in refs:
                try:
                    out: ChunkOutput = ray.get(ref)
                except ray.exceptions.RayError as err:
                    raise WorkerError(f"a chunk's Ray task failed: {type(err).__name__}") from err
                yield out

        yield run
