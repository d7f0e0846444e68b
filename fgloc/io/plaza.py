"""Converter of the Plaza1 and Plaza2 range-only data sets into the fgloc log format (v1).

The data (Djugash, Hamner and Roth, "Navigating with ranging radios: five data sets with ground
truth", J. Field Robotics 26(9), 2009) ship in GTSAM's `Data/` folder as three files each:

- `<Name>_DR.txt`: dead reckoning, `time  distance_travelled  heading_change` per line, each
  line the motion since the line before (m, rad);
- `<Name>_TD.txt`: ranges, `time  antenna_id  beacon_id  range` (m; the antenna is always 2);
- `<Name>_.mat`: `GT` (`time x y heading`, the INS/GPS ground truth), `TL` (`beacon_id x y`,
  the surveyed beacons), and DR, TD and an integrated DR path again (not used here).

All three share one clock. Plaza2's ground-truth heading points backwards (its odometry
integrates from heading + pi), so its truth `yaw` is shifted by pi to point along body +x.
Lines that do not parse are skipped and counted per file, never fatal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.core.records import Anchor, Odometry, Range, Truth
from fgloc.io.imports import ImportReport as BaseReport
from fgloc.io.logformat import ReadReport
from fgloc.io.names import IMPORT
from fgloc.io.outputs import own_files

VEHICLE = "vehicle"
# heading of the ground truth minus the direction of the vehicle's body +x, per data set
DATASETS: dict[str, tuple[str, float]] = {"plaza1": ("Plaza1", 0.0), "plaza2": ("Plaza2", math.pi)}

# Odometry noise, one standard deviation per record (not fitted to the ground truth):
# distance: 2 % of the step, the usual order of wheel-odometry scale error, with a 1 mm floor;
# yaw: the rms heading rate the odometry reports while the wheels stand still (its own gyro
# bias and noise, measured from the DR file alone), times the step's duration.
DISTANCE_SIGMA_FRACTION = 0.02
MIN_DISTANCE_SIGMA_M = 1e-3
STANDSTILL_M = 1e-3  # a DR step shorter than this: the vehicle stands still
DEFAULT_YAW_RATE_SIGMA = 0.01  # rad/s, when a DR file never stands still
MIN_YAW_RATE_SIGMA = 1e-4  # rad/s, keeps sigma_yaw > 0


def beacon_id(number: int) -> str:
    """The node ID of the data set's beacon `number`."""
    return f"beacon{number}"


@dataclass
class ImportReport(BaseReport):
    """A Plaza import's report: also the odometry's yaw-rate sigma it measured."""

    yaw_rate_sigma: float = DEFAULT_YAW_RATE_SIGMA

    def notes(self) -> list[str]:
        return [f"  odometry yaw-rate sigma {self.yaw_rate_sigma:.3g} rad/s (at standstill)"]


def gtsam_data_dir() -> Path:
    """The `Data/` folder of the installed gtsam package."""
    import gtsam

    return Path(gtsam.__file__).resolve().parent / "Data"


def import_plaza(name: str, out_dir: Path, data_dir: Path | None = None) -> ImportReport:
    """Convert data set `name` (`plaza1` or `plaza2`) into `out_dir/log.jsonl.gz` (beacons,
    then ranges and odometry in time order) and `out_dir/truth.jsonl.gz`; `data_dir` defaults
    to gtsam's own Data folder."""
    key = name.lower()
    if key not in DATASETS:
        raise ConfigError(f"unknown Plaza data set '{name}': choose one of {sorted(DATASETS)}")
    stem, yaw_offset = DATASETS[key]
    folder = gtsam_data_dir() if data_dir is None else Path(data_dir)
    report = ImportReport(key, Path(out_dir) / "log.jsonl.gz", Path(out_dir) / "truth.jsonl.gz")
    ground_truth, beacons = read_plaza_mat_file(folder / f"{stem}_.mat")
    dr, dr_source = read_plaza_table_file(folder / f"{stem}_DR.txt", 3)
    td, td_source = read_plaza_table_file(folder / f"{stem}_TD.txt", 4)
    report.sources += [dr_source, td_source]
    report.yaw_rate_sigma = standstill_yaw_rate(dr)
    anchors = [Anchor(beacon_id(n), (x, y, 0.0)) for n, (x, y) in sorted(beacons.items())]
    timed: list[Odometry | Range] = [
        *odometry_records(dr, report.yaw_rate_sigma, dr_source),
        *range_records(td, beacons, td_source),
    ]
    timed.sort(key=lambda r: r.t)  # stable; Plaza1's TD file has two blocks out of order
    with own_files(Path(out_dir), IMPORT):  # fgloc's earlier ones replaced, no others
        report.write(report.log_path, [*anchors, *timed])
        report.write(report.truth_path, truth_records(ground_truth, yaw_offset))
    return report


def read_plaza_mat_file(path: Path) -> tuple[np.ndarray, dict[int, tuple[float, float]]]:
    """The ground truth (rows `t x y heading`) and the beacons (ID -> x, y) of a Plaza .mat."""
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    if not path.is_file():
        raise LogFormatError(str(path), 0, "no such file (pass the folder that holds it)")
    try:
        mat = loadmat(str(path))
    except (OSError, ValueError, MatReadError) as err:
        raise LogFormatError(str(path), 0, f"not a readable MATLAB file ({err})") from err
    gt, tl = (np.asarray(mat.get(k, np.empty((0, 0))), dtype=float) for k in ("GT", "TL"))
    if gt.ndim != 2 or gt.shape[1] != 4 or len(gt) == 0:
        raise LogFormatError(str(path), 0, "needs a variable GT of rows 't x y heading'")
    if tl.ndim != 2 or tl.shape[1] != 3 or len(tl) == 0 or np.any(tl[:, 0] != np.round(tl[:, 0])):
        raise LogFormatError(str(path), 0, "needs a variable TL of rows 'beacon_id x y'")
    good = np.all(np.isfinite(gt), axis=1)
    beacons = {int(n): (float(x), float(y)) for n, x, y in tl}
    return gt[good], beacons


def read_plaza_table_file(path: Path, columns: int) -> tuple[np.ndarray, ReadReport]:
    """The rows of a whitespace-separated Plaza text file, each with two more columns (its line
    number and that of the non-blank line before it), and the report of the lines that were
    not `columns` finite numbers."""
    if not path.is_file():
        raise LogFormatError(str(path), 0, "no such file (pass the folder that holds it)")
    source = ReadReport(source=str(path))
    rows: list[list[float]] = []
    before = 0
    with open(path, encoding="utf-8", errors="replace") as stream:
        for line_no, line in enumerate(stream, start=1):
            source.lines = line_no
            if not line.strip():
                continue
            try:
                rows.append([*_numbers(line, columns), line_no, before])
                source.records += 1
            except ValueError as err:
                source.add_bad(line_no, str(err), line.strip())
            before = line_no
    return np.array(rows, dtype=float).reshape(-1, columns + 2), source


def _drop(source: ReadReport, line: float, reason: str, row: np.ndarray) -> None:
    """Count a line that parsed but cannot become a record."""
    source.records -= 1
    source.add_bad(int(line), reason, " ".join(f"{v:g}" for v in row[:-2]))


def _numbers(line: str, columns: int) -> list[float]:
    parts = line.split()
    if len(parts) != columns:
        raise ValueError(f"expected {columns} numbers (got {len(parts)})")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError("not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError("not finite")
    return values


def standstill_yaw_rate(dr: np.ndarray) -> float:
    """The rms heading rate (rad/s) the odometry reports over steps where it barely moves."""
    if len(dr) < 2:
        return DEFAULT_YAW_RATE_SIGMA
    dt = np.diff(dr[:, 0])
    still = (np.abs(dr[1:, 1]) < STANDSTILL_M) & (dt > 0)
    if not np.any(still):
        return DEFAULT_YAW_RATE_SIGMA
    rate = float(np.sqrt(np.mean((dr[1:, 2][still] / dt[still]) ** 2)))
    return max(rate, MIN_YAW_RATE_SIGMA)


def odometry_records(dr: np.ndarray, yaw_rate_sigma: float, source: ReadReport) -> list[Odometry]:
    """One record per DR line, from the previous line's time (so the first line only starts
    the clock). An arc of length `distance` turning by `heading_change` has its chord along
    half the turn in the body frame at t0. A line right after a skipped one has no start."""
    out: list[Odometry] = []
    for prev, row in pairwise(dr):
        (t0, line0), (t, dist, dyaw, line, before) = prev[[0, 3]], row
        if before != line0 or t <= t0:
            why = "follows a skipped line" if before != line0 else "is not later than the last"
            _drop(source, line, f"odometry step {why}", row)
            continue
        delta = (dist * math.cos(dyaw / 2), dist * math.sin(dyaw / 2), 0.0)
        sigma = max(DISTANCE_SIGMA_FRACTION * abs(dist), MIN_DISTANCE_SIGMA_M)
        sigma_yaw = yaw_rate_sigma * (t - t0)
        out.append(Odometry(t0, t, VEHICLE, delta, dyaw, _sig(sigma), _sig(sigma_yaw)))
    return out


def _sig(value: float) -> float:
    return float(f"{value:.4g}")


def range_records(
    td: np.ndarray, beacons: dict[int, tuple[float, float]], source: ReadReport
) -> list[Range]:
    """One `range` from the vehicle to `beacon<N>` per TD line; other beacons are counted."""
    out: list[Range] = []
    for row in td:
        t, _, number, distance, line, _ = row
        if number not in beacons or distance < 0:
            why = "negative range" if distance < 0 else "beacon not surveyed in TL"
            _drop(source, line, why, row)
            continue
        out.append(Range(float(t), VEHICLE, beacon_id(int(number)), float(distance)))
    return out


def truth_records(ground_truth: np.ndarray, yaw_offset: float) -> list[Truth]:
    """The ground truth as `truth` records, `yaw` turned by -yaw_offset onto body +x."""
    return [
        Truth(
            float(t), VEHICLE, (float(x), float(y), 0.0), _wrap(heading - yaw_offset), group=VEHICLE
        )
        for t, x, y, heading in ground_truth
    ]


def _wrap(angle: float) -> float:
    return math.remainder(float(angle), math.tau)
