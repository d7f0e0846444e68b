"""Result documents: the node status report (`status.json`) and reading TUM trajectories
back. The files themselves are written as a run goes by `fgloc.io.outputs.RunOutputs`."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from fgloc.core.results import NodeStatus
from fgloc.io.logformat import ReadReport


def status_document(
    status: Iterable[NodeStatus],
    counts: dict[str, int],
    report: ReadReport,
    run: dict[str, Any],
    warnings: Iterable[str] = (),
) -> dict[str, Any]:
    """Each node's state (and why a node could not be localised), what the reader skipped,
    record counts, warnings about the anchors, and how far the run got (`run.state`:
    running, finished or interrupted)."""
    return {
        "run": run,
        "warnings": list(warnings),
        "nodes": [_node_document(s) for s in status],
        "counts": dict(sorted(counts.items())),
        "read": {
            "source": report.source,
            "lines": report.lines,
            "records": report.records,
            "bad": report.bad,
            "by_reason": dict(report.by_reason),
            "first_bad": [{"line": b.line_no, "reason": b.reason} for b in report.first_bad],
            "warnings": report.warnings,
        },
    } | ({"frame": report.geo.report()} if report.geo.origin is not None else {})


def read_tum_trajectory_file(path: Path) -> list[tuple[float, float, float, float]]:
    """(t, x, y, z) rows of a TUM file."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, x, y, z, *_ = (float(v) for v in line.split())
            rows.append((t, x, y, z))
    return rows


def _node_document(s: NodeStatus) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "id": s.node_id,
        "state": s.state,
        "reason": s.reason,
        "measurements": s.measurements,
        "ambiguous": s.ambiguous,
    }
    if s.hop is not None or s.hop_changes:
        doc["hop"], doc["hop_changes"] = s.hop, s.hop_changes
    if s.undetermined is not None:
        doc["undetermined"] = {"world_direction": s.undetermined, "sigma_m": s.undetermined_sigma_m}
    if s.mirror is not None:
        doc["mirror"] = s.mirror
    if s.self_checks:
        doc["self_checks"], doc["self_check"] = s.self_checks, s.self_check
    if s.checks:
        doc["checks"] = s.checks
    if s.calibration:
        doc["calibration"] = s.calibration
    return doc
