"""The output folder of a run, written as the run goes so that an interruption loses nothing.

- `estimates.jsonl` and one TUM file per node (`tum/<id>.tum`) are appended as estimates
  are produced, whole lines in one `write` call each batch, so a SIGKILL at any moment leaves
  every file readable up to its last complete line.
- `status.json` (node states, counts, read report, warnings, run state) is rewritten
  atomically — a temporary file, then a rename — at most every `checkpoint_s` of wall time
  and at the end; `config.yaml` is written atomically at the start.
- The folder is held by one run at a time, and the outputs of an earlier run in it are removed
  first, only those fgloc's manifest lists (`fgloc.io.folder`): stale results never sit
  beside new ones, and a user's files are never touched.
- Node IDs become file names injectively (`fgloc.io.names.safe_name`), so `a/b`, `a_b` and
  a long ID's shortened form never collide.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fgloc.core.errors import OutputError, UnsafeOutputError
from fgloc.core.records import Estimate
from fgloc.io.folder import OutputFolder, write_text_atomic
from fgloc.io.geo import GeoTracks
from fgloc.io.logformat import record_line
from fgloc.io.names import ESTIMATES, GEOJSON_NAME, RECORDING, Product, safe_name

ESTIMATES_NAME = "estimates.jsonl"
STATUS_NAME = "status.json"
CONFIG_NAME = "config.yaml"
TUM_DIR = "tum"
_held: list[OutputFolder] = []  # folders this process holds until it ends (`claim_recording`)
_held_files: list[Any] = []  # and single files' folders (`claim_file`)


def tum_file_name(node_id: str) -> str:
    """The TUM file of a node: a plain file name, one per ID (`safe_name`)."""
    return f"{safe_name(node_id)}.tum"


def _finite(value: Any) -> Any:
    """`value` with every non-finite float (a diverged solve, an empty mean) made null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def json_document(doc: Any) -> str:
    """A report document (`status.json`, `floors.json`) as strict JSON text: NaN and
    Infinity, which JSON does not have, are written as null."""
    return json.dumps(_finite(doc), indent=2, allow_nan=False) + "\n"


def prepare_output_dir(out_dir: Path, inputs: Sequence[Path | str] = ()) -> OutputFolder:
    """Lock the folder (typed error if it cannot be used), refuse what is not fgloc's, clear
    fgloc's own earlier estimates there and list the new ones (`estimates.jsonl`,
    `status.json`, `config.yaml`, `tum/`) before they are written."""
    folder = OutputFolder(out_dir)
    folder.open([ESTIMATES], inputs)
    try:
        for name in (CONFIG_NAME, ESTIMATES_NAME, STATUS_NAME, TUM_DIR):
            folder.add(name, ESTIMATES.group)
        (out_dir / TUM_DIR).mkdir(exist_ok=True)
    except OSError as err:
        folder.close()
        raise OutputError(f"cannot use output folder {out_dir}: {err}") from err
    except BaseException:
        folder.close()
        raise
    return folder


@contextmanager
def output_folder(
    out_dir: Path, products: Sequence[Product], inputs: Sequence[Path | str] = ()
) -> Iterator[OutputFolder]:
    """`out_dir` open for `products` while the block runs: held, fgloc's earlier outputs of
    those kinds removed (others refused); the block lists (`add`) each file before writing it."""
    folder = OutputFolder(out_dir)
    folder.open(products, inputs)
    try:
        yield folder
    finally:
        folder.close()


@contextmanager
def own_files(out_dir: Path, product: Product, inputs: Sequence[Path | str] = ()) -> Iterator[None]:
    """While writing `product`'s files (all of `product.names`, no patterns) into `out_dir`:
    the folder held, fgloc's earlier ones removed (others refused), the new ones listed."""
    with output_folder(out_dir, [product], inputs) as folder:
        for name in product.names:
            folder.add(name, product.group)
        yield


@contextmanager
def owned_file(path: Path, inputs: Sequence[Path | str] = ()) -> Iterator[Path]:
    """A single file the user names (`snapshot --out view.png`, `plan edges --out p.jsonl`,
    `--png`, `--rerun-file`) while the block writes it: listed in the manifest of its folder
    (which must exist) and the folder held; one that fgloc wrote there before is replaced, a
    file no manifest lists (the user's) is refused, and so is an input at that path."""
    from glob import escape

    if path.is_dir() and not path.is_symlink():
        raise UnsafeOutputError(f"{path} is a folder: name the file to write")
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: no folder {path.parent}")
    product = Product(f"file {path.name}", (escape(path.name),))
    with output_folder(path.parent, [product], inputs) as folder:
        folder.add(path.name, product.group)
        yield path


def claim_file(path: Path, inputs: Sequence[Path | str] = ()) -> Path:
    """`owned_file` for a file written until this process ends (a `--rerun-file` recording)."""
    holder = owned_file(path, inputs)
    holder.__enter__()
    _held_files.append(holder)
    return path


def claim_recording(out_dir: Path) -> Path:
    """`out_dir/recording.rrd` for `--rerun save`, listed as fgloc's (an earlier one of
    fgloc's removed; one that is not refused), the folder held until this process ends."""
    folder = OutputFolder(out_dir)
    folder.open([RECORDING])
    folder.add(RECORDING.names[0], RECORDING.group)
    _held.append(folder)
    return out_dir / RECORDING.names[0]


class AppendFile:
    """A file written in whole records (lines, frames), each batch in one `os.write` call
    (its rest, if the kernel took only part). `truncate`: start it empty."""

    def __init__(self, path: Path, truncate: bool = False, exclusive: bool = False) -> None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if truncate else 0)
        flags |= os.O_EXCL if exclusive else 0  # never into a file that is already there
        try:
            self.fd = os.open(path, flags, 0o644)
        except OSError as err:
            raise OutputError(f"cannot create {path}: {err}") from err
        self.path = path

    def write_lines(self, lines: list[str]) -> None:
        self.write("".join(lines).encode())

    def write(self, data: bytes) -> None:
        try:
            while data:
                data = data[os.write(self.fd, data) :]
        except OSError as err:
            raise OutputError(f"cannot write {self.path}: {err}") from err

    def close(self) -> None:
        os.close(self.fd)


class RunOutputs:
    """The files of one run in `out_dir`; `write()` per round, `checkpoint()` often, `close()`."""

    def __init__(
        self,
        out_dir: Path,
        config_yaml: str,
        checkpoint_s: float = 2.0,
        inputs: Sequence[Path | str] = (),
        geo: GeoTracks | None = None,
    ) -> None:
        self.folder = prepare_output_dir(out_dir, inputs)
        self.out_dir = out_dir
        self.geo = geo  # `--wgs84`: each estimate's `lla`, and DIR/tracks.geojson at the end
        if geo is not None and os.path.lexists(out_dir / GEOJSON_NAME):
            # fgloc's own earlier one went with the folder's estimates group: this is a user's
            self.folder.close()
            raise UnsafeOutputError(
                f"{out_dir / GEOJSON_NAME} was not written by fgloc: --wgs84 would replace it "
                "(move it, or use another --out)"
            )
        try:
            write_text_atomic(out_dir / CONFIG_NAME, config_yaml)
            self._estimates = AppendFile(out_dir / ESTIMATES_NAME, exclusive=True)
        except BaseException:
            self.folder.close()
            raise
        self._tum: dict[str, AppendFile] = {}
        self.checkpoint_s = checkpoint_s
        self._last_checkpoint = -float("inf")
        self.count = 0

    def write(self, estimates: Iterable[Estimate]) -> None:
        """Append estimates to `estimates.jsonl` and to each node's TUM file."""
        rows = list(estimates)
        if not rows:
            return
        if self.geo is not None:
            rows = self.geo.annotate(rows)
        self._estimates.write_lines([record_line(e) for e in rows])  # never a NaN
        per_node: dict[str, list[str]] = {}
        for e in rows:
            x, y, z = e.xyz
            per_node.setdefault(e.id, []).append(f"{e.t:.6f} {x:.4f} {y:.4f} {z:.4f} 0 0 0 1\n")
        for node_id, lines in per_node.items():
            self._tum_file(node_id).write_lines(lines)
        self.count += len(rows)

    def _geojson(self) -> dict[str, Any]:
        """Write DIR/tracks.geojson (none without an origin); what `status.json` says."""
        assert self.geo is not None
        written = self.geo.frame.origin is not None
        if written:
            self.folder.add(GEOJSON_NAME, ESTIMATES.group)
            write_text_atomic(self.out_dir / GEOJSON_NAME, self.geo.geojson())
        return {
            "tracks": GEOJSON_NAME if written else None,
            "nodes": len(self.geo.tracks),
            "estimates_before_an_origin": self.geo.without_origin,
        }

    def _tum_file(self, node_id: str) -> AppendFile:
        if node_id not in self._tum:
            name = tum_file_name(node_id)
            self.folder.add(f"{TUM_DIR}/{name}", ESTIMATES.group)
            self._tum[node_id] = AppendFile(self.out_dir / TUM_DIR / name, exclusive=True)
        return self._tum[node_id]

    def due(self) -> bool:
        """Whether `checkpoint_s` of wall time has passed since `status.json` was written."""
        return time.monotonic() - self._last_checkpoint >= self.checkpoint_s

    def checkpoint(self, status: dict[str, Any]) -> None:
        """Rewrite `status.json` now, atomically."""
        self._last_checkpoint = time.monotonic()
        write_text_atomic(self.out_dir / STATUS_NAME, json_document(status))

    def close(self, status: dict[str, Any]) -> None:
        """The final `status.json`, and every file closed."""
        try:
            if self.geo is not None:
                status = status | {"wgs84": self._geojson()}
            self.checkpoint(status)
        finally:
            self._estimates.close()
            for f in self._tum.values():
                f.close()
            self.folder.close()
