"""Smoothing many logs: each log one task, on this machine one after the other (`local`) or as
Ray tasks (`ray`: a local Ray instance by default, an existing cluster at `address`). Every
log gets `OUT/<log name>/` as one log gets `OUT/` (its estimates, TUM files and status.json),
and a status of its own: a bad log is reported and the others finish. A task whose worker
process dies is run again (up to `RETRIES` times) and reported if it never finishes.

Ray is the optional extra `fgloc[distributed]`; the local engine needs nothing more.
"""

from __future__ import annotations

import ipaddress
import itertools
import json
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

from fgloc.core import stops
from fgloc.core.config import EstimatorConfig
from fgloc.core.errors import ConfigError, FglocError, Interrupted, WorkerError
from fgloc.core.progress import progress_bar as tqdm  # a bar on a terminal only
from fgloc.core.records import Record
from fgloc.estimator.chunked import ChunkMap, ChunkOutput
from fgloc.io.folder import OutputFolder
from fgloc.io.logformat import ReadReport
from fgloc.io.names import RUNS_NAME, Product, folder_name
from fgloc.io.outputs import STATUS_NAME, json_document, write_text_atomic

Engine = Literal["local", "ray"]
RETRIES = 2  # runs of a task again after its worker process died
CONNECT_GRACE_S = 2.0  # beyond --connect-timeout-s, for ray.init to report a failure itself
CONNECT_TIMEOUT_S = 30.0  # a Ray cluster that does not answer within this is an error
LOOPBACK = "127.0.0.1"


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
    exit_code: int = 0  # a failed log: its error's exit code (fgloc.core.errors), 1 if untyped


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
    from fgloc.pipeline.loop import read_records, run_batch

    start = time.perf_counter()
    report: ReadReport | None = None
    try:
        cfg = EstimatorConfig.model_validate(config)
        records, report = read_records(log, strict=strict, limits=cfg.limits)
        summary = run_batch(records, cfg, report, Path(out_dir), progress=False)
    except Interrupted:
        raise  # a stop on request stops every log
    except Exception as err:  # one log's failure, whatever it is, must not stop the others
        reason = f"failed: {type(err).__name__}: {err}"
        bad = report.bad if report is not None else 0
        code = err.exit_code if isinstance(err, FglocError) else 1
        wall_s = time.perf_counter() - start
        return LogStatus(log, out_dir, reason, bad_records=bad, wall_s=wall_s, exit_code=code)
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
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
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
                _on_ray(jobs, (address, connect_timeout_s), task, cpus, statuses, bar.update)
            else:
                for i, job in enumerate(jobs):
                    statuses[i] = task(*job)
                    bar.update(1)
    finally:  # interrupted too: what finished is said, and what a stop cut short
        statuses = [_as_its_folder_says(s) for s in statuses]
        document = {"engine": engine, "logs": [asdict(s) for s in statuses]}
        try:
            with stops.held():  # a second signal must not cut the list of what finished
                write_text_atomic(out / RUNS_NAME, json_document(document))
        finally:
            folder.close()
    return statuses


def _as_its_folder_says(status: LogStatus) -> LogStatus:
    """A log that a stop caught under way has no status from its task; its folder's
    `status.json` says how far it got (`interrupted`, and the estimates written)."""
    if status.state != "not run":
        return status
    try:
        run = json.loads((Path(status.out_dir) / STATUS_NAME).read_text())["run"]
        return replace(
            status,
            state=str(run["state"]),
            rounds=int(run.get("rounds", 0)),
            estimates=int(run.get("estimates", 0)),
            wall_s=float(run.get("wall_s", 0.0)),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return status  # not started: no status.json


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
    cluster: tuple[str | None, float],  # its address (None: a local Ray), connect timeout
    task: Task,
    cpus: int,
    statuses: list[LogStatus],
    advance: Callable[[int], object],
) -> None:
    """Fill `statuses` as the tasks end, in any order."""
    with _ray_session(*cluster) as ray:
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
def _ray_session(
    address: str | None, connect_timeout_s: float = CONNECT_TIMEOUT_S
) -> Iterator[Any]:
    """Ray, connected to the cluster at `address` or to a local instance it starts (and
    stops again); an instance already connected is used as it is. A cluster that cannot be
    reached within `connect_timeout_s` is a `WorkerError` (Ray itself would retry for ever);
    the local instance listens on 127.0.0.1 only."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    with _loopback_stays_loopback(not address or _on_loopback(address)):
        _init_ray(ray, address, connect_timeout_s)
        try:
            yield ray
        finally:
            ray.shutdown()


def _init_ray(ray: Any, address: str | None, timeout_s: float) -> None:
    """`ray.init`, after a check that the cluster answers at all, keeping fgloc's own SIGINT
    and SIGTERM handlers (`ray.init` replaces the SIGTERM one)."""
    if address and address not in ("auto", "local") and "://" not in address:
        _probe(address, timeout_s)
    kwargs: dict[str, Any] = {"log_to_driver": False}
    if address:
        kwargs["address"] = address
        # Ray's C++ client logs every retry of a peer that is not a Ray head: errors only
        os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")
    else:  # a local instance: this machine only (no dashboard, every service on loopback)
        kwargs.update(include_dashboard=False, _node_ip_address=LOOPBACK)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    watchdog = _ConnectWatchdog(address, timeout_s) if address else None
    try:
        ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError, ray.exceptions.RayError) as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise WorkerError(f"cannot connect to {where}: {reason}") from err
    finally:
        if watchdog is not None:
            watchdog.cancel()
        for signum, handler in handlers.items():
            if handler is not None:
                signal.signal(signum, handler)


class _ConnectWatchdog:
    """Ends the process when `ray.init` has not connected within the timeout: a peer that
    speaks HTTP/2 but is no Ray head (the Ray Client port, another gRPC service) passes the
    probe, and `ray.init` then retries in C++ for ever, deaf to Ctrl-C. No log has been
    smoothed yet (every task waits for the connection), so one line and the exit code of a
    `WorkerError` are all there is to say; the kernel lets go of the output folder's lock."""

    def __init__(self, address: str, timeout_s: float) -> None:
        self.address = address
        self.timeout_s = timeout_s
        self.timer = threading.Timer(timeout_s + CONNECT_GRACE_S, self._expire)
        self.timer.daemon = True
        self.timer.start()

    def _expire(self) -> None:
        line = (
            f"fgloc: error: cannot connect to the Ray cluster at {self.address}: no Ray head "
            f"answered within {self.timeout_s:g} s (--connect-timeout-s); is it the head's "
            "GCS port (6379 by default)?\n"
        )
        os.write(2, line.encode())
        os._exit(WorkerError.exit_code)

    def cancel(self) -> None:
        self.timer.cancel()


def _probe(address: str, timeout_s: float) -> None:
    """A TCP connection to the cluster's `host:port`, so that nothing listening there (or
    no route to it) is said within the timeout instead of Ray's endless retries."""
    host, _, port = address.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(f"a Ray address is host:port, not '{address}'") from None
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host.strip("[]"), number), timeout=timeout_s) as conn:
            speaks = os.environ.get("RAY_USE_TLS", "0") in ("0", "") and _speaks_grpc(
                conn, deadline
            )
    except OSError as err:
        timed_out = isinstance(err, TimeoutError)
        reason = f"no answer within {timeout_s:g} s" if timed_out else (err.strerror or str(err))
        raise WorkerError(
            f"cannot reach the Ray cluster at {address}: {reason} "
            "(is `ray start --head` running there?)"
        ) from err
    if speaks is False:
        raise WorkerError(
            f"{address} does not answer as a Ray cluster (no gRPC answer within {timeout_s:g} s)"
        )


def _speaks_grpc(conn: socket.socket, deadline: float) -> bool | None:
    """Whether the server answers an HTTP/2 preface with its SETTINGS frame, as Ray's GCS
    (gRPC) does; None when it closed the connection without a word (let Ray say why)."""
    conn.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
    head = b""
    while len(head) < 9:
        conn.settimeout(max(0.001, deadline - time.monotonic()))
        try:
            chunk = conn.recv(9 - len(head))
        except TimeoutError:
            return False
        if not chunk:
            return None if not head else False
        head += chunk
    return head[3] == 4  # frame type 4: SETTINGS


def _on_loopback(address: str) -> bool:
    host = address.rpartition(":")[0].strip("[]")
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


@contextmanager
def _loopback_stays_loopback(active: bool) -> Iterator[None]:
    """Ray replaces a loopback address (of the cluster, of this node) by this host's
    interface address when it takes itself to be on a cluster (Ray 2.x,
    `services.get_node_ip_address`): while a session on this machine lasts, it is not."""
    try:
        from ray._private import ray_constants
    except ImportError:  # another Ray layout: nothing to keep
        active = False
    if not active:
        yield
        return
    before = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if before is not None:
            ray_constants.ENABLE_RAY_CLUSTER = before


def _collect(ray: Any, ref: Any, job: tuple[str, str, dict[str, Any], bool]) -> LogStatus:
    """A task's status; a task that failed in Ray itself (its worker died more often than
    it was retried, or it raised) is reported as failed, never lost."""
    try:
        status: LogStatus = ray.get(ref)
        return status
    except ray.exceptions.RayError as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return LogStatus(job[0], job[1], f"failed: {type(err).__name__}: {reason}", exit_code=1)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ConfigError("the ray engine needs Ray: pip install 'fgloc[distributed]'") from err
    return ray


def _smooth_with(
    fn: Callable[[list[Record], EstimatorConfig], ChunkOutput],
    records: list[Record],
    config: EstimatorConfig,
) -> ChunkOutput:
    """A Ray task: one chunk smoothed by `fn` (a Ray task is a plain function)."""
    return fn(records, config)


@contextmanager
def ray_chunk_map(
    address: str | None, connect_timeout_s: float = CONNECT_TIMEOUT_S
) -> Iterator[ChunkMap]:
    """A chunk map (`ChunkedSmoother`) that runs one long log's chunks as Ray tasks (a task
    whose worker dies is run again, up to `RETRIES` times; one that still fails fails the
    log, as a typed `WorkerError`)."""
    with _ray_session(address, connect_timeout_s) as ray:
        remote = ray.remote(max_retries=RETRIES)(_smooth_with)

        def run(
            fn: Callable[[list[Record], EstimatorConfig], ChunkOutput],
            chunks: Iterable[list[Record]],
            configs: Iterable[EstimatorConfig],
        ) -> Iterator[ChunkOutput]:
            # the chunk function as given (`smooth_chunk` with the smoother's plug-ins)
            refs = [remote.remote(fn, c, cfg) for c, cfg in zip(chunks, configs, strict=False)]
            for ref in refs:
                try:
                    out: ChunkOutput = ray.get(ref)
                except ray.exceptions.RayError as err:
                    raise WorkerError(f"a chunk's Ray task failed: {type(err).__name__}") from err
                yield out

        yield run
