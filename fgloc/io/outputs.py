"""The output folder of a run, written as the run goes so that an interruption loses nothing.

- `estimates.jsonl` and one TUM file per node (`tum/<id>.tum`) are appended as estimates
  are produced, whole lines in one `write` call each batch, so a SIGKILL at any moment leaves
  every file readable up to its last complete line.
- `status.json` (node states, counts, read report, warnings, run state) is rewritten
  atomically — a temporary file, then a rename — at most every `checkpoint_s` of wall time
  and at the end; `config.yaml` is written atomically at the start.
- The outputs of an earlier run in the same folder are removed first (only the files fgloc
  writes), so stale results never sit beside new ones.
- Node IDs become file names injectively (percent-encoding), so `a/b` and `a_b` never collide.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fgloc.errors import OutputError
from fgloc.logformat import record_to_json
from fgloc.measurements import Estimate

ESTIMATES_NAME = "estimates.jsonl"
STATUS_NAME = "status.json"
CONFIG_NAME = "config.yaml"
TUM_DIR = "tum"
OWN_FILES = (ESTIMATES_NAME, STATUS_NAME, CONFIG_NAME)  # a recording is rewritten by --rerun save
MAX_NAME_BYTES = 200


def tum_file_name(node_id: str) -> str:
    """The TUM file of a node: its ID percent-encoded (injective: `a/b` -> `a%2Fb`, `a_b`
    stays), with very long IDs shortened by a hash of the whole ID."""
    name = quote(node_id, safe="-_")
    if name.startswith("."):  # no hidden files, no `.` or `..`
        name = "%2E" + name[1:]
    if len(name.encode()) > MAX_NAME_BYTES:
        digest = hashlib.sha1(node_id.encode()).hexdigest()[:16]
        name = f"{name[: MAX_NAME_BYTES - 20]}~{digest}"
    return f"{name}.tum"


def write_text_atomic(path: Path, text: str) -> None:
    """Replace `path` with `text` so that a reader sees the old file or the new, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err}") from err


def prepare_output_dir(out_dir: Path) -> None:
    """Create the folder (typed error if it cannot be), and clear fgloc's own earlier outputs."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in OWN_FILES:
            (out_dir / name).unlink(missing_ok=True)
        if (out_dir / TUM_DIR).is_dir():
            shutil.rmtree(out_dir / TUM_DIR)
        (out_dir / TUM_DIR).mkdir()
    except OSError as err:
        raise OutputError(f"cannot use output folder {out_dir}: {err}") from err


class AppendFile:
    """A file written in whole records (lines, frames), each batch in one `os.write` call
    (its rest, if the kernel took only part). `truncate`: start it empty."""

    def __init__(self, path: Path, truncate: bool = False) -> None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if truncate else 0)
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

    def __init__(self, out_dir: Path, config_yaml: str, checkpoint_s: float = 2.0) -> None:
        prepare_output_dir(out_dir)
        self.out_dir = out_dir
        write_text_atomic(out_dir / CONFIG_NAME, config_yaml)
        self._estimates = AppendFile(out_dir / ESTIMATES_NAME)
        self._tum: dict[str, AppendFile] = {}
        self.checkpoint_s = checkpoint_s
        self._last_checkpoint = -float("inf")
        self.count = 0

    def write(self, estimates: Iterable[Estimate]) -> None:
        """Append estimates to `estimates.jsonl` and to each node's TUM file."""
        rows = list(estimates)
        if not rows:
            return
        self._estimates.write_lines(
            [json.dumps(record_to_json(e), separators=(",", ":")) + "\n" for e in rows]
        )
        per_node: dict[str, list[str]] = {}
        for e in rows:
            x, y, z = e.xyz
            per_node.setdefault(e.id, []).append(f"{e.t:.6f} {x:.4f} {y:.4f} {z:.4f} 0 0 0 1\n")
        for node_id, lines in per_node.items():
            self._tum_file(node_id).write_lines(lines)
        self.count += len(rows)

    def _tum_file(self, node_id: str) -> AppendFile:
        if node_id not in self._tum:
            self._tum[node_id] = AppendFile(self.out_dir / TUM_DIR / tum_file_name(node_id))
        return self._tum[node_id]

    def due(self) -> bool:
        """Whether `checkpoint_s` of wall time has passed since `status.json` was written."""
        return time.monotonic() - self._last_checkpoint >= self.checkpoint_s

    def checkpoint(self, status: dict[str, Any]) -> None:
        """Rewrite `status.json` now, atomically."""
        self._last_checkpoint = time.monotonic()
        write_text_atomic(self.out_dir / STATUS_NAME, json.dumps(status, indent=2) + "\n")

    def close(self, status: dict[str, Any]) -> None:
        """The final `status.json`, and every file closed."""
        self.checkpoint(status)
        self._estimates.close()
        for f in self._tum.values():
            f.close()
