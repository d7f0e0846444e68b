"""Writers of results: `estimates.jsonl` in the log format, one TUM file per node (so evo
scores them as they are), and the node status report."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import IO

from fgloc.estimator.frontend import NodeStatus
from fgloc.logformat import open_text, write_records
from fgloc.measurements import Estimate


class EstimateWriter:
    """Streams estimates to `DIR/estimates.jsonl` as they are produced (causal output)."""

    def __init__(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / "estimates.jsonl"
        self._stream: IO[str] = open_text(self.path, "w")
        self.count = 0

    def write(self, estimates: Iterable[Estimate]) -> None:
        self.count += write_records(self._stream, estimates)

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> EstimateWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_tum_trajectory_files(estimates: Iterable[Estimate], out_dir: Path) -> list[Path]:
    """One `<id>.tum` per node: `t x y z qx qy qz qw`, identity orientation (no attitude)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    per_node: dict[str, list[Estimate]] = defaultdict(list)
    for est in estimates:
        per_node[est.id].append(est)
    paths = []
    for node_id, rows in sorted(per_node.items()):
        rows.sort(key=lambda e: e.t)
        path = out_dir / f"{_safe_name(node_id)}.tum"
        with open(path, "w", encoding="utf-8") as stream:
            for e in rows:
                x, y, z = e.xyz
                stream.write(f"{e.t:.6f} {x:.4f} {y:.4f} {z:.4f} 0 0 0 1\n")
        paths.append(path)
    return paths


def read_tum_trajectory_file(path: Path) -> list[tuple[float, float, float, float]]:
    """(t, x, y, z) rows of a TUM file."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, x, y, z, *_ = (float(v) for v in line.split())
            rows.append((t, x, y, z))
    return rows


def write_status_json(status: Iterable[NodeStatus], counts: dict[str, int], path: Path) -> None:
    """Each node's final state (and why a node could not be localised), and record counts."""
    doc = {
        "nodes": [
            {
                "id": s.node_id,
                "state": s.state,
                "reason": s.reason,
                "measurements": s.measurements,
                "ambiguous": s.ambiguous,
            }
            for s in status
        ],
        "counts": dict(sorted(counts.items())),
    }
    path.write_text(json.dumps(doc, indent=2) + "\n")


def _safe_name(node_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in node_id)
