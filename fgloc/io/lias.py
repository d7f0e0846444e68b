"""Converter of the LIAS planar rigid-body UWB recordings into the fgloc log format (v1 and
its `body` extension).

The data: Jiang et al., "Efficient Planar Pose Estimation via UWB Measurements", ICRA 2023
(arXiv 2209.06779), repository LIAS-CUHKSZ/Efficient-Pose-Estimation-via-UWB-measurements,
MIT licence, copyright 2023 Haodong Jiang. A trolley carries three tags at known offsets;
eight anchors stand at one height; every anchor ranges every tag at about 100 Hz, and a
motion-capture system gives the body's pose. Each run is two CSV files:

- `UWB_dynamic_exp_<run>.csv`: `time, a0-t0, a0-t1, a0-t2, a1-t0, ..., a7-t2` (m);
- `motion_capture_dynamic_exp_<run>.csv`: `time, x, y, z, qw, qx, qy, qz`, the position of the
  body's centroid and its orientation (the quaternion scalar first, as the data set's
  README says).

Times are naive wall-clock strings (`2022-08-15 9:42:24.766`) of one clock; the log's time is
seconds since the run's earliest UWB line, the truth on the same origin. The motion-capture
body frame points down (its z axis is the world's -z), with the tags' published offsets in
the frame turned upright by half a turn about its x axis: the body's pose here is that
upright frame's (found by fitting the offsets to the ranges, which gives the published ones
with y negated in the down-pointing frame). Cells that are empty or not a positive number are
skipped and counted with their line, never fatal.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from datetime import datetime, timedelta
from pathlib import Path
from typing import TextIO

import numpy as np

from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.core.limits import DEFAULT_LIMITS
from fgloc.core.records import Anchor, Body, Range, Record, Truth
from fgloc.io.imports import ImportReport
from fgloc.io.logformat import ReadReport
from fgloc.io.names import IMPORT
from fgloc.io.outputs import own_files
from fgloc.io.sources import MAX_LINE_BYTES

BODY = "trolley"
RUNS = ("fast", "mid", "slow")
N_ANCHORS, N_TAGS = 8, 3
# the data set's README: tags in the body frame, anchors in the world frame (m)
TAG_OFFSETS: tuple[tuple[float, float, float], ...] = (
    (-0.0689, -0.1423, 0.0011),
    (-0.0750, 0.1402, 0.0016),
    (0.2034, 0.1451, -0.0008),
)
ANCHORS: tuple[tuple[float, float, float], ...] = (
    (-3.4203, 3.0053, 1.0442),
    (0.0016, 3.0110, 1.0446),
    (3.6056, 2.9795, 1.0463),
    (3.6011, -0.0008, 1.0422),
    (3.5674, -3.0087, 1.0443),
    (-0.0072, -2.9652, 1.0444),
    (-3.4673, -2.9587, 1.0445),
    (-3.4858, -0.0098, 1.0457),
)
RANGE_SIGMA_M = 0.1  # declared: a starting value (the smoother fits its scale)
TIME_FORMATS = ("%Y-%m-%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S")
EPOCH = datetime(2000, 1, 1)


def anchor_id(j: int) -> str:
    return f"A{j}"


def tag_id(k: int) -> str:
    return f"T{k}"


def import_lias(run: str, data_dir: Path, out_dir: Path) -> ImportReport:
    """Convert run `run` (fast, mid or slow) of the LIAS folder `data_dir` into
    `out_dir/log.jsonl.gz` (anchors, the body's tags, then the ranges in time order) and
    `out_dir/truth.jsonl.gz`."""
    if run not in RUNS:
        raise ConfigError(f"unknown LIAS run '{run}': choose one of {', '.join(RUNS)}")
    folder = Path(data_dir)
    out = Path(out_dir)
    report = ImportReport(f"lias {run}", out / "log.jsonl.gz", out / "truth.jsonl.gz")
    uwb, uwb_source = read_table(folder / f"UWB_dynamic_exp_{run}.csv", 1 + N_ANCHORS * N_TAGS)
    mocap, mocap_source = read_table(folder / f"motion_capture_dynamic_exp_{run}.csv", 8)
    report.sources += [uwb_source, mocap_source]
    if not uwb:
        raise LogFormatError(str(uwb_source.source), 0, "no UWB line with a time")
    t0 = min(t for _, t, _ in uwb)  # the earliest, wherever it is in the file
    untimed: list[Record] = [Anchor(anchor_id(j), xyz) for j, xyz in enumerate(ANCHORS)]
    untimed += [Body(BODY, tag_id(k), off) for k, off in enumerate(TAG_OFFSETS)]
    ranges = list(range_records(uwb, t0, uwb_source))
    ranges.sort(key=lambda r: r.t)  # stable: a file's lines out of order are put in order
    truth = list(truth_records(mocap, t0, mocap_source))
    truth.sort(key=lambda r: r.t)
    with own_files(out, IMPORT):  # fgloc's earlier ones replaced, no others
        report.write(report.log_path, [*untimed, *ranges])
        report.write(report.truth_path, truth)
    return report


Row = tuple[int, int, list[str]]  # line number, time (microseconds), the other cells


def read_table(path: Path, columns: int) -> tuple[list[Row], ReadReport]:
    """The lines of a LIAS CSV with a readable time, after the header; a line with another
    number of cells or an unreadable time is counted in the report."""
    if not path.is_file():
        raise LogFormatError(str(path), 0, "no such file (pass the folder that holds it)")
    source = ReadReport(source=str(path))
    rows: list[Row] = []
    with open(path, encoding="utf-8", errors="replace") as stream:
        for line_no, line in enumerate(_lines(stream), start=1):
            source.lines = line_no
            if line is None:
                source.add_bad(line_no, f"line longer than {MAX_LINE_BYTES} bytes", "")
                continue
            text = line.strip()
            if not text or (line_no == 1 and text.lower().startswith("time")):
                continue
            cells = text.split(",")
            if len(cells) != columns:
                source.add_bad(line_no, f"expected {columns} cells (got {len(cells)})", text)
                continue
            t = _microseconds(cells[0])
            if t is None:
                source.add_bad(line_no, "time not 'YYYY-MM-DD HH:MM:SS.fff'", text)
                continue
            rows.append((line_no, t, cells[1:]))
            source.records += 1
    return rows, source


def _lines(stream: TextIO) -> Iterator[str | None]:
    """The stream's lines, each at most `MAX_LINE_BYTES` characters read (None for a longer
    one, the rest of it skipped): a line without an end costs no more memory than that."""
    while True:
        line = stream.readline(MAX_LINE_BYTES + 1)
        if not line:
            return
        if len(line) > MAX_LINE_BYTES and not line.endswith("\n"):
            while (more := stream.readline(MAX_LINE_BYTES)) and not more.endswith("\n"):
                pass
            yield None
        else:
            yield line


def _microseconds(text: str) -> int | None:
    """A naive wall-clock time as whole microseconds since 2000 (no time zone assumed; an
    integer, so that differences are exact)."""
    for fmt in TIME_FORMATS:
        try:
            stamp = datetime.strptime(text.strip(), fmt)
        except ValueError:
            continue
        return (stamp - EPOCH) // timedelta(microseconds=1)
    return None


def _number(cell: str) -> float | None:
    try:
        value = float(cell)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def range_records(rows: Sequence[Row], t0: int, source: ReadReport) -> Iterator[Range]:
    """One `range` per cell that is a positive number, at most `max_range_m`: anchor A<j> to
    tag T<k>. A line with cells that are not is counted once, the columns named."""
    for line_no, t, cells in rows:
        skipped = []
        for col, cell in enumerate(cells):
            value = _number(cell)
            if value is None or not 0.0 < value <= DEFAULT_LIMITS.max_range_m:
                skipped.append(col + 2)
                continue
            j, k = divmod(col, N_TAGS)
            yield Range((t - t0) / 1e6, anchor_id(j), tag_id(k), value, RANGE_SIGMA_M)
        if skipped:
            columns = ", ".join(str(c) for c in skipped[:5]) + (", ..." if len(skipped) > 5 else "")
            reason = f"range cells empty or not a positive number (columns {columns})"
            source.add_bad(line_no, reason, ",".join(cells)[:200])


def truth_records(rows: Sequence[Row], t0: int, source: ReadReport) -> Iterator[Truth]:
    """The body's pose per motion-capture line: its centroid and the heading of its upright
    frame (see the module's note)."""
    for line_no, t, cells in rows:
        values = [_number(c) for c in cells]
        if any(v is None for v in values):
            source.add_bad(line_no, "motion capture cell not a number", ",".join(cells))
            continue
        x, y, z, qw, qx, qy, qz = (float(v) for v in values if v is not None)
        if max(abs(x), abs(y)) > DEFAULT_LIMITS.max_coord_m or abs(z) > DEFAULT_LIMITS.max_height_m:
            source.add_bad(line_no, "motion capture position out of bounds", ",".join(cells))
            continue
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not 0.5 <= norm <= 2.0:
            source.add_bad(line_no, "quaternion not a rotation (tracking lost)", ",".join(cells))
            continue
        yield Truth((t - t0) / 1e6, BODY, (x, y, z), upright_yaw(qw, qx, qy, qz), group="body")


def upright_yaw(qw: float, qx: float, qy: float, qz: float) -> float:
    """The heading of the body frame turned upright (R(q) diag(1, -1, -1)): its x axis in the
    world, R(q) e_x, projected on the horizontal."""
    q = np.array([qw, qx, qy, qz]) / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, a, b, c = q
    x_axis = (1 - 2 * (b * b + c * c), 2 * (a * b + w * c))  # R(q)[0, 0], R(q)[1, 0]
    return math.atan2(x_axis[1], x_axis[0])
